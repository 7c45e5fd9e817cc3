"""Gallery-cache housekeeping: ``anyvisloc gallery-cache`` (:mod:`.cache`) lists a map's gallery
caches by their keys and prunes those nothing can use."""

__all__ = ['cache']
