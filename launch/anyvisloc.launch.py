"""Launch the gallery and localizer nodes with the package's config files, optionally the
``gps_input`` MAVLink bridge, and the static transform the fix frame needs (a ROS 2 install only:
``launch`` and ``launch_ros`` are not on PyPI).

    ros2 launch anyvisloc_ros anyvisloc.launch.py map_path:=/data/town models_dir:=/data/models
    ros2 launch anyvisloc_ros anyvisloc.launch.py namespace:=uav1 use_sim_time:=true \\
        gps_input:=true connection:=/dev/ttyACM0 publish_telemetry:=true
    ros2 launch anyvisloc_ros anyvisloc.launch.py gps_input:=true message:=global_position_sensor   # PX4

``map_path`` / ``models_dir`` override the params files only when given.  The params files' root
keys are ``/**/<node>``, so they apply under any namespace.  ``camera_tf:=true`` publishes
base_link -> camera_optical_frame (``camera_xyz``, ``camera_rpy`` in radians; the default is the
localizer's default mount): navsat_transform looks the fix frame up in TF.

Relative paths inside the params files (map_path, cache_path) are resolved against the working
directory of the nodes, which is the directory ``ros2 launch`` was started from.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _nodes(context):
    def arg(name):
        return LaunchConfiguration(name).perform(context)

    namespace = arg('namespace')
    common = {'use_sim_time': arg('use_sim_time').lower() in ('true', '1')}
    if arg('map_path'):
        common['map_path'] = arg('map_path')
    if arg('models_dir'):
        common['models.models_dir'] = arg('models_dir')
    actions = [
        Node(package='anyvisloc_ros', executable='gallery', name='gallery', namespace=namespace,
             parameters=[arg('gallery_params'), common], output='screen', emulate_tty=True),
        Node(package='anyvisloc_ros', executable='localizer', name='localizer', namespace=namespace,
             parameters=[arg('localizer_params'), {**common, 'fix_frame_id': arg('fix_frame_id')}],
             output='screen', emulate_tty=True),
    ]
    if arg('gps_input').lower() in ('true', '1'):
        bridge = {'use_sim_time': common['use_sim_time'], 'publish_telemetry': arg('publish_telemetry').lower()
                  in ('true', '1')}
        if arg('connection'):
            bridge['connection'] = arg('connection')
        if arg('message'):
            bridge['message'] = arg('message')
        actions.append(Node(package='anyvisloc_ros', executable='gps_input', name='gps_input', namespace=namespace,
                            parameters=[arg('gps_input_params'), bridge], output='screen', emulate_tty=True))
    if arg('camera_tf').lower() in ('true', '1'):
        x, y, z = arg('camera_xyz').split()
        roll, pitch, yaw = arg('camera_rpy').split()
        actions.append(Node(package='tf2_ros', executable='static_transform_publisher', name='camera_tf',
                            namespace=namespace, output='screen',
                            arguments=['--x', x, '--y', y, '--z', z, '--roll', roll, '--pitch', pitch, '--yaw', yaw,
                                       '--frame-id', arg('base_frame'), '--child-frame-id', arg('fix_frame_id')]))
    return actions


def generate_launch_description():
    share = get_package_share_directory('anyvisloc_ros')
    cfg = os.path.join(share, 'config')
    args = [
        ('gallery_params', os.path.join(cfg, 'gallery.yaml'), 'Parameters of the gallery node.'),
        ('localizer_params', os.path.join(cfg, 'localizer.yaml'), 'Parameters of the localizer node.'),
        ('gps_input_params', os.path.join(cfg, 'gps_input.yaml'), 'Parameters of the gps_input bridge.'),
        ('namespace', '', 'Namespace of all nodes.'),
        ('map_path', '', "Reference map for both nodes ('' = the params files' map_path)."),
        ('models_dir', '', "ONNX models folder ('' = the params files' models.models_dir)."),
        ('use_sim_time', 'false', 'Use /clock (bag playback with --clock).'),
        ('gps_input', 'false', 'Also start the gps_input MAVLink bridge.'),
        ('connection', '', "pymavlink connection string for the bridge ('' = gps_input.yaml's)."),
        ('message', '', "The bridge's message: gps_input (ArduPilot) or global_position_sensor (PX4) "
                        "('' = gps_input.yaml's)."),
        ('publish_telemetry', 'false', "The bridge publishes the autopilot's attitude and altitude."),
        ('camera_tf', 'true', 'Publish the static transform base_frame -> fix_frame_id.'),
        ('base_frame', 'base_link', 'Parent frame of the camera transform (the Imu frame).'),
        ('fix_frame_id', 'camera_optical_frame', "The localizer's fix_frame_id."),
        ('camera_xyz', '0 0 0', 'Camera position in base_frame, metres ("x y z").'),
        ('camera_rpy', '-1.5707963 0 -1.5707963', 'Camera rotation, radians ("roll pitch yaw"; the default '
                                                  'is the localizer default camera_mount_rpy_deg).'),
    ]
    return LaunchDescription([DeclareLaunchArgument(n, default_value=d, description=t) for n, d, t in args]
                             + [OpaqueFunction(function=_nodes)])
