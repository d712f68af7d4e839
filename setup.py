"""Build script for vslam_control (ament_python package, also pip-installable)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'vslam_control'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.rviz') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/config/robots', glob('config/robots/*.urdf')),
    ],
    package_data={package_name: ['data/*.yaml', 'data/robots/*.urdf']},
    include_package_data=True,
    python_requires='>=3.10',
    install_requires=[
        'setuptools',
        'numpy>=1.24',
        'numba>=0.60',
        'pin>=3.0',
        'matplotlib>=3.6',
        'pyyaml>=6',
        'mcap>=1.1',
        'mcap-ros2-support>=0.5',
        'rosbags>=0.10',
        'ros-jazzy-rclpy[fastrtps]',
        'ros-jazzy-common-interfaces',
        'opencv-python-headless>=4.8',
        'dask[distributed]>=2024.1',      # vslam_study --scheduler: a study's runs on a Dask cluster
        'mujoco>=3.2',                    # simulator_node.plant: mujoco (issue 26), an independent plant
    ],
    extras_require={
        'test': ['pytest>=7', 'pytest-xdist>=3', 'ruff>=0.4', 'example-robot-data', 'colcon-core', 'colcon-ros',
                 'colcon-python-setup-py'],
    },
    zip_safe=True,
    maintainer='vslam_control maintainers',
    maintainer_email='maintainers@vslam-control.org',
    description='Task-space control of robot manipulators from a hybrid visual SLAM observer (ROS 2 Jazzy).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'vslam_sim = vslam_control.cli.sim:main',
            'vslam_run = vslam_control.cli.run:main',
            'vslam_replay = vslam_control.cli.replay:main',
            'vslam_study = vslam_control.cli.study:main',
            'vslam_markers = vslam_control.cli.markers:main',
            'vslam_calibrate = vslam_control.cli.calibrate:main',
            'simulator_node = vslam_control.ros.simulator_node:main',
            'landmark_node = vslam_control.ros.landmark_node:main',
            'camera_node = vslam_control.ros.camera_node:main',
            'marker_detector_node = vslam_control.ros.marker_detector_node:main',
            'observer_node = vslam_control.ros.observer_node:main',
            'controller_node = vslam_control.ros.controller_node:main',
            'command_watchdog_node = vslam_control.ros.command_watchdog_node:main',
            'vslam_composed = vslam_control.ros.composed:main',
            'vslam_viz = vslam_control.ros.viz_node:main',
        ],
    },
)
