"""Launch the gallery and localizer nodes with the package's config files (a ROS 2 install only:
``launch`` and ``launch_ros`` are not on PyPI).

    ros2 launch anyvisloc_ros anyvisloc.launch.py
    ros2 launch anyvisloc_ros anyvisloc.launch.py gallery_params:=/path/gallery.yaml \\
        localizer_params:=/path/localizer.yaml namespace:=uav1

Relative paths inside the params files (map_path, cache_path) are resolved against the working
directory of the nodes, which is the directory ``ros2 launch`` was started from.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory('anyvisloc_ros')
    gallery_params = LaunchConfiguration('gallery_params')
    localizer_params = LaunchConfiguration('localizer_params')
    namespace = LaunchConfiguration('namespace')
    return LaunchDescription([
        DeclareLaunchArgument('gallery_params', default_value=os.path.join(share, 'config', 'gallery.yaml'),
                              description='Parameters of the gallery node.'),
        DeclareLaunchArgument('localizer_params', default_value=os.path.join(share, 'config', 'localizer.yaml'),
                              description='Parameters of the localizer node.'),
        DeclareLaunchArgument('namespace', default_value='', description='Namespace of both nodes.'),
        Node(package='anyvisloc_ros', executable='gallery', name='gallery', namespace=namespace,
             parameters=[gallery_params], output='screen', emulate_tty=True),
        Node(package='anyvisloc_ros', executable='localizer', name='localizer', namespace=namespace,
             parameters=[localizer_params], output='screen', emulate_tty=True),
    ])
