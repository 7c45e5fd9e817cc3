rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    anyvisloc.replay_info: '{"altitude": "PointStamped: point.z = camera height above
      the map datum, x/y NaN", "attitude": "Imu orientation = base_link in true-north
      ENU; camera = true_to_grid(convergence) @ R_imu @ mount (anyvisloc_ros.interfaces.imu_to_camera_R)",
      "format": "anyvisloc-replay-info/1", "frames": {"camera": "camera_optical_frame",
      "ground_truth": "map", "imu": "base_link"}, "noise": {"alt_m": 0.0, "pitch_deg":
      0.0, "seed": 0, "yaw_deg": 0.0}, "options": {"altitude": "datum", "bag_version":
      9, "image_topic": "/camera/image_raw/compressed", "jpeg_quality": 85, "limit":
      null, "map_mode": "aerial", "mount_rpy_deg": [-90.0, 0.0, -90.0], "placeholder_anchor":
      "EPSG:32633,500000,5000000", "rate_hz": 2.0, "raw": false, "samples_glob": null,
      "start_time_ns": 1700000000000000000}, "placeholder_anchor": null, "placeholder_anchor_scenes":
      [], "scenes": [{"anchor": {"crs": "EPSG:32633", "geoid_undulation": null, "height_offset":
      0.0, "origin_easting": 436000.0, "origin_northing": 5272000.0, "source": "reference-json"},
      "anchor_is_placeholder": false, "folder": "/tmp/tmpdalsqn7v/views", "reference":
      "/work/main/demo/scene/L01_reference.json", "scene_id": "L01"}], "skipped":
      [], "tool": "anyvisloc replay", "written": 12}'
  duration:
    nanoseconds: 5500000000
  files:
  - duration:
      nanoseconds: 5500000000
    message_count: 73
    path: demo_town.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 73
  relative_file_paths:
  - demo_town.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 12
    topic_metadata:
      name: /camera/image_raw/compressed
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  - message_count: 12
    topic_metadata:
      name: /camera/camera_info
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/CameraInfo
      type_description_hash: 
        RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275
  - message_count: 12
    topic_metadata:
      name: /imu/data
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 12
    topic_metadata:
      name: /altitude
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  - message_count: 12
    topic_metadata:
      name: /ground_truth/pose
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 12
    topic_metadata:
      name: /ground_truth/fix
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/NavSatFix
      type_description_hash: 
        RIHS01_62223ab3fe210a15976021da7afddc9e200dc9ec75231c1b6a557fc598a65404
  - message_count: 1
    topic_metadata:
      name: /anyvisloc/replay_info
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  version: 9
