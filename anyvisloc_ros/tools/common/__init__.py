"""What several tool groups share, and imports none of them: scoring a sample, summarizing a run
and writing its report (:mod:`.report`), running a config over samples in this process
(:mod:`.runner`), reading bags back (:mod:`.bagio`) and a DDS domain of its own for each node
graph the tools start (:mod:`.dds_domain`)."""

__all__ = ['bagio', 'dds_domain', 'report', 'runner']
