"""The embedded demo: the project's own synthetic town and the sample bag made from it
(:mod:`.scene`, which the latency and soak benchmarks also use), and ``anyvisloc demo``
(:mod:`.cli`), the main job on that scene from nothing."""

__all__ = ['cli', 'scene']
