"""``anyvisloc fly``: a GNSS-denied mission flown in closed loop with a real autopilot in SITL, on
the localizer's fixes (docs/design.md, Closed-loop flight).

The autopilot simulates the vehicle; a camera simulator renders the view from its true pose in
simulated time; the gallery, localizer and gps_input nodes run as on a drone, on the autopilot's
own attitude and baro; the vehicle takes off on the simulator's GNSS, loses it after the first
leg, and finishes the survey on the fixes.  The report judges the EKF against the truth.

- :mod:`.link`: the ground station's MAVLink link (parameters, modes, the mission, a message log);
- :mod:`.ardupilot`: ArduCopter SITL with its second GPS fed by the bridge;
- :mod:`.px4`: PX4 SITL (SIH) with the bridge as EKF2's auxiliary global position (it flies on
  GNSS; at the GNSS loss PX4 blind-lands, not yet understood);
- :mod:`.survey`: the mission over the map;
- :mod:`.camera`: the camera simulator (truth -> Image, CameraInfo and /clock);
- :mod:`.mission`: one flight, start to end;
- :mod:`.outcome`: the flight's numbers, plots and summary;
- :mod:`.cli`: the command.
"""
__all__ = ['ardupilot', 'camera', 'cli', 'link', 'mission', 'outcome', 'px4', 'survey']
