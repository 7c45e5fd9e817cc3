"""Scoring the localizer on AnyVisLoc samples: ``anyvisloc evaluate`` in-process (:mod:`.evaluate`)
and through the real nodes over DDS (``--bag``: :mod:`.bag_eval` over :mod:`.dds_eval`),
``anyvisloc sweep`` (:mod:`.sweep`) and ``anyvisloc calibrate`` (:mod:`.calibrate`), with what they
run on: the resumable evaluation job (:mod:`.evaljob`), its checkpoint (:mod:`.checkpoint`), the Ray
pool (:mod:`.ray_eval`) and the integrity statistics per hard case (:mod:`.integrity`)."""

__all__ = ['bag_eval', 'calibrate', 'checkpoint', 'dds_eval', 'evaljob', 'evaluate', 'integrity', 'ray_eval',
           'sweep']
