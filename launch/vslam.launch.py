"""The pipeline under `ros2 launch` (a full ROS 2 install: `launch` and `launch_ros` are not on the package index).

    ros2 launch vslam_control vslam.launch.py [config:=paper.yaml] [mode:=lockstep|realtime]
        [use_composition:=false|true] [sensor:=ideal|camera] [viz:=true|false]

``config``: a scenario in the package's config/ or an absolute path (the nodes' --params-file); ``mode``: every
node's ``mode``; ``use_composition:=true`` starts the nodes composed in one process (``vslam_composed``, one
EventsExecutor, in-process hand-off) instead of one process each; ``sensor`` must be the config's ``/**.sensor``
(camera: camera_node + marker_detector_node instead of landmark_node); ``viz:=true`` (default) also starts
``vslam_viz``, which publishes the robot description, TF, markers and paths live (what vslam_run's recorder writes
into its bags; README, "Viewing a run"). The run ends when the simulator does. Record it with
``ros2 bag record -a -s mcap``.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, Shutdown
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    config = LaunchConfiguration('config')
    mode = LaunchConfiguration('mode')
    composed = LaunchConfiguration('use_composition')
    sensor = LaunchConfiguration('sensor')
    # os.path.join semantics: an absolute config replaces the share directory
    scenario = PathJoinSubstitution([FindPackageShare('vslam_control'), 'config', config])
    params = [scenario, {'mode': mode}]
    separate = UnlessCondition(composed)

    def only(which):
        return IfCondition(PythonExpression(["'", composed, "' != 'true' and '", sensor, f"' == '{which}'"]))

    return LaunchDescription([
        DeclareLaunchArgument('config', default_value='paper.yaml',
                              description="scenario parameter file: a name in the package's config/ or a path"),
        DeclareLaunchArgument('mode', default_value='lockstep', choices=['lockstep', 'realtime'],
                              description='lockstep (deterministic) or realtime'),
        DeclareLaunchArgument('use_composition', default_value='false', choices=['true', 'false'],
                              description='true: the nodes composed in one process (vslam_composed)'),
        DeclareLaunchArgument('sensor', default_value='ideal', choices=['ideal', 'camera'],
                              description="the config's /**.sensor: ideal (landmark_node) or camera"),
        DeclareLaunchArgument('viz', default_value='true', choices=['true', 'false'],
                              description='also start vslam_viz: robot description, TF, markers and paths live'),
        Node(package='vslam_control', executable='simulator_node', parameters=params, output='screen',
             condition=separate, on_exit=Shutdown()),
        Node(package='vslam_control', executable='landmark_node', parameters=params, output='screen',
             condition=only('ideal')),
        Node(package='vslam_control', executable='camera_node', parameters=params, output='screen',
             condition=only('camera')),
        Node(package='vslam_control', executable='marker_detector_node', parameters=params, output='screen',
             condition=only('camera')),
        Node(package='vslam_control', executable='observer_node', parameters=params, output='screen',
             condition=separate),
        Node(package='vslam_control', executable='controller_node', parameters=params, output='screen',
             condition=separate),
        Node(package='vslam_control', executable='vslam_composed', arguments=['--sensor', sensor],
             parameters=params, output='screen', condition=IfCondition(composed), on_exit=Shutdown()),
        Node(package='vslam_control', executable='vslam_viz', parameters=[{'scenario': scenario}], output='screen',
             condition=IfCondition(LaunchConfiguration('viz'))),
    ])
