# gps_input bridge parameters (ros2 run anyvisloc_ros gps_input --ros-args --params-file config/gps_input.yaml).
#
# The localizer's ~/fix -> MAVLink GPS_INPUT (ArduPilot) or GLOBAL_POSITION_SENSOR (PX4); with publish_telemetry, the autopilot's ATTITUDE and
# GLOBAL_POSITION_INT -> the localizer's /imu/data and /altitude.  README "Feeding the flight
# controller" says which autopilot parameters go with it.  Every key is a declared ROS parameter.

/**/gps_input:
  ros__parameters:
    # sensor_msgs/NavSatFix from the localizer.
    fix_topic: '/localizer/fix'
    # pymavlink connection string: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial device
    # (/dev/ttyACM0; baud from 'baud').
    connection: 'udpout:127.0.0.1:14550'
    # Serial baud rate.
    baud: 921600
    # Our MAVLink system id (the autopilot's, as for a companion computer).
    source_system: 1
    # Our MAVLink component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    source_component: 191
    # What carries the fix: 'gps_input' (GPS_INPUT: ArduPilot's GPS_TYPE 14) or 'global_position_sensor'
    # (GLOBAL_POSITION_SENSOR: PX4's auxiliary global position, EKF2_AGP*; a NO_FIX is never sent,
    # whatever no_fix says, as PX4 reads no health flag). One of: gps_input, global_position_sensor.
    message: 'gps_input'
    # GLOBAL_POSITION_SENSOR id: the autopilot's EKF2_AGP0_ID.
    sensor_id: 1
    # On a NO_FIX send GPS_INPUT with fix_type 0 ('send': the autopilot sees the GPS lose its fix at
    # once) or nothing ('skip': it times the GPS out). One of: send, skip.
    no_fix: 'send'
    # satellites_visible of a GPS_INPUT FIX (ArduPilot checks it).
    satellites_visible: 10
    # GPS_INPUT gps_id (0 = the first GPS).
    gps_id: 0
    # Metres of 1-sigma per unit DOP: hdop = horiz_accuracy / uere_m (so DOP checks agree with the
    # accuracies).
    uere_m: 5.0
    # EGM96 grid for the MSL altitude ('' = egm96_15.gtx in the PROJ data dirs).
    geoid_grid: ''
    # Geoid height N used for MSL without a grid (NaN = none: MSL = ellipsoidal height, vert_accuracy
    # widened).
    geoid_undulation: .nan
    # nav_msgs/Odometry whose twist gives GPS_INPUT velocity ('' = none: velocity flagged ignored).
    # Its world frame must be true-north ENU.  GLOBAL_POSITION_SENSOR has no velocity.
    velocity_topic: ''
    # Odometry older than this (to the fix stamp) is not used.
    velocity_max_age_s: 0.5
    # Publish the autopilot's ATTITUDE as Imu and GLOBAL_POSITION_INT as the localizer's altitude.
    publish_telemetry: false
    # Where the Imu from ATTITUDE goes.
    imu_topic: '/imu/data'
    # Where the PointStamped altitude (map datum) goes.
    altitude_topic: '/altitude'
    # frame_id of the Imu (the autopilot's body, FLU).
    imu_frame_id: 'base_link'
    # Tilt 1-sigma the Imu declares (about both horizontal axes) when the autopilot gives none
    # (ATTITUDE carries no covariance).
    tilt_sigma_deg: 1.0
    # Heading 1-sigma the Imu declares (about the up axis) when the autopilot gives none: a
    # calibrated magnetometer in flight is good to a few degrees, near motors or steel 5-30;
    # ArduPilot streams no attitude covariance.
    heading_sigma_deg: 10.0
    # Ask a PX4 autopilot for ODOMETRY and declare its EKF's own roll/pitch/yaw variances while
    # they are fresher than 2 s (ArduPilot is not asked: it denies the stream, and the parameters
    # stand).  The localizer floors the heading at its imu_heading_sigma_floor_deg.
    sigmas_from_autopilot: true
    # Rate asked of the autopilot for ATTITUDE and GLOBAL_POSITION_INT (publish_telemetry).
    stream_rate_hz: 20.0
    # 'msl': GLOBAL_POSITION_INT.alt + msl_to_datum_m - height_offset; 'relative': relative_alt +
    # home_datum_height_m. One of: msl, relative.
    altitude_source: 'msl'
    # Map-datum height minus MSL (0 for EGM96/MSL maps; N for an ellipsoidal map).
    msl_to_datum_m: 0.0
    # The map anchor's height_offset (map z = datum height - height_offset).
    height_offset: 0.0
    # Map z of the autopilot's home point ('relative').
    home_datum_height_m: 0.0
    # Period of our HEARTBEAT.
    heartbeat_period_s: 1.0
    # No autopilot heartbeat for this long: link lost (diagnostics WARN).
    link_timeout_s: 3.0
    # Wait between attempts to reopen the connection.
    reconnect_period_s: 2.0
    # Period of /diagnostics.
    diagnostics_period_s: 1.0
    # Each bad-input reason is logged at most once per this period.
    log_throttle_s: 2.0
