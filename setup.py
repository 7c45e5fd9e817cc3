"""ament_python package: works under colcon (ros2 run) and from a plain pip/venv install."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'anyvisloc_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'numpy>=1.24,<3',
        'opencv-python-headless>=4.8',
        'onnxruntime>=1.17',
        'pyproj>=3.6',
        'rasterio>=1.3',
        'rosbags>=0.10',
        'mcap>=1.2',
        'mcap-ros2-support>=0.5',
        'pyyaml>=6',
        'tqdm>=4.60',
        'matplotlib>=3.7',
        'scipy>=1.10',
        'pymavlink>=2.4.40',
        'setuptools',
    ],
    extras_require={
        # On a machine with a ROS 2 Jazzy install these come from apt; in a venv, from PyPI.
        'ros': ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces', 'ros-jazzy-domain-coordinator'],
        'test': ['pytest>=7', 'pytest-timeout>=2', 'hypothesis>=6.100', 'import-linter>=2.1'],
        # Scale-out evaluation on a Ray cluster (optional).
        'scale': ['ray>=2.30'],
        # CUDA / TensorRT providers (models.provider); replaces the CPU onnxruntime wheel:
        # pip uninstall onnxruntime && pip install -e .[gpu]
        'gpu': ['onnxruntime-gpu>=1.20'],
    },
    zip_safe=True,
    maintainer='anyvisloc_ros developers',
    maintainer_email='dev@anyvisloc.invalid',
    description='GNSS-free UAV visual localization against an orthophoto + DSM reference map.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'gallery = anyvisloc_ros.nodes.gallery_node:main',
            'localizer = anyvisloc_ros.nodes.localizer_node:main',
            'gps_input = anyvisloc_ros.nodes.gps_input_node:main',
            'anyvisloc = anyvisloc_ros.cli:main',
        ],
    },
)
