"""Flights: what a flight asks of the localizer, from its per-frame answers (:mod:`.metrics`,
ROS-free), and the flight part of a bag report, its plots and printed lines (:mod:`.report`).  The
place for closed-loop flight tooling."""

__all__ = ['metrics', 'report']
