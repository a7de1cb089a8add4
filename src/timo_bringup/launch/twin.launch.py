"""Launch the twin on a full ROS 2 Jazzy install: ``ros2 launch timo_bringup twin.launch.py``.

Mirrors ``timo twin`` (the pip-only bringup): the plant and the controller as two processes,
both reading the scenario file as ``--params-file``.

Arguments: ``scenario:=<file>`` (default: the paper's scenario in this package's share/config),
``mode:=lockstep|realtime``, ``namespace:=<ns>``.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_scenario = os.path.join(get_package_share_directory('timo_bringup'), 'config',
                                    'paper_scenario.yaml')
    scenario = LaunchConfiguration('scenario')
    namespace = LaunchConfiguration('namespace')
    return LaunchDescription([
        DeclareLaunchArgument('scenario', default_value=default_scenario,
                              description='scenario YAML in the ros__parameters layout'),
        DeclareLaunchArgument('mode', default_value='lockstep',
                              description='plant mode: lockstep or realtime'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of the whole twin'),
        Node(package='timo_sim_node', executable='plant_node', name='timo_plant',
             namespace=namespace, output='screen',
             parameters=[scenario, {'mode': LaunchConfiguration('mode')}]),
        Node(package='timo_controller_node', executable='controller_node',
             name='timo_controller', namespace=namespace, output='screen',
             parameters=[scenario]),
    ])
