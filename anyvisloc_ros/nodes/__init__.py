"""The ROS 2 nodes: thin rclpy adapters (parameters, topics, timers) over
:mod:`anyvisloc_ros.session` and :mod:`anyvisloc_ros.codec`.  Entry points: ``gallery_node.main``,
``localizer_node.main``."""
