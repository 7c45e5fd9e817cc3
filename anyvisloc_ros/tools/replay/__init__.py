"""``anyvisloc replay``: AnyVisLoc scenes -> a rosbag2 MCAP bag.  The command (:mod:`.cli`) over
the bag writer (:mod:`.writer`), the per-sample messages (:mod:`.messages`) and the replayer's
options and report (:mod:`.options`).  Reading bags back is :mod:`anyvisloc_ros.tools.common.bagio`."""

__all__ = ['cli', 'messages', 'options', 'writer']
