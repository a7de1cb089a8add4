"""Launch the twin on a full ROS 2 Jazzy install: ``ros2 launch timo_bringup twin.launch.py``.

Mirrors ``timo twin`` (the pip-only bringup), both reading the scenario file as
``--params-file``:

* ``layout:=composed`` (default): plant and controller (and the recorder with
  ``record:=true``) in one process, ``twin_container`` (how the twin keeps up with its
  0.5 ms period);
* ``layout:=processes``: one process per node (how a real controller is tested against the
  twin); with ``record:=true`` the plant and controller wait for the recorder before t = 0.

Arguments: ``scenario:=<file>`` (default: the paper's scenario in this package's share/config),
``mode:=lockstep|realtime``, ``namespace:=<ns>``, ``layout:=composed|processes``,
``record:=true|false``, ``bag:=<directory>`` (default: bags/rosbag2_<date-time>),
``live:=true|false`` (the live bridge: Foxglove on ``ws://127.0.0.1:<port>``),
``port:=<n>`` (default 8765).
Ctrl-C ends every node cleanly (the recorder finishes its bag).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_scenario = os.path.join(get_package_share_directory('timo_bringup'), 'config',
                                    'paper_scenario.yaml')
    scenario = LaunchConfiguration('scenario')
    namespace = LaunchConfiguration('namespace')
    mode = LaunchConfiguration('mode')
    record = LaunchConfiguration('record')
    bag = LaunchConfiguration('bag')
    layout = LaunchConfiguration('layout')
    composed = IfCondition(PythonExpression(["'", layout, "' == 'composed'"]))
    processes = IfCondition(PythonExpression(["'", layout, "' == 'processes'"]))
    processes_record = IfCondition(PythonExpression(
        ["'", layout, "' == 'processes' and '", record, "'.lower() == 'true'"]))
    live = LaunchConfiguration('live')
    port = LaunchConfiguration('port')
    processes_live = IfCondition(PythonExpression(
        ["'", layout, "' == 'processes' and '", live, "'.lower() == 'true'"]))
    # processes layout: plant and controller wait for the recorder and the live bridge (so
    # the bag starts at t = 0 whichever reader is matched first)
    readers = ["('", record, "'.lower() == 'true') + ('", live, "'.lower() == 'true')"]
    waits = PythonExpression(['1 + ', *readers])
    listens = PythonExpression(readers)
    roles = PythonExpression(
        ["'plant controller' + (' recorder' if '", record, "'.lower() == 'true' else '')"
         " + (' live' if '", live, "'.lower() == 'true' else '')"])
    return LaunchDescription([
        DeclareLaunchArgument('scenario', default_value=default_scenario,
                              description='scenario YAML in the ros__parameters layout'),
        DeclareLaunchArgument('mode', default_value='lockstep',
                              description='plant mode: lockstep or realtime'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of the whole twin'),
        DeclareLaunchArgument('layout', default_value='composed',
                              description='composed (one process) or processes'),
        DeclareLaunchArgument('record', default_value='false',
                              description='record every twin topic into bag'),
        DeclareLaunchArgument('bag', default_value='',
                              description='bag directory (default bags/rosbag2_<date-time>)'),
        DeclareLaunchArgument('live', default_value='false',
                              description='serve the twin to Foxglove (live bridge)'),
        DeclareLaunchArgument('port', default_value='8765',
                              description='TCP port of the live bridge'),
        # composed: one process; every node reads its own section of the scenario file (no
        # name= here: it would rename every node of the process)
        Node(package='timo_bringup', executable='twin_container', namespace=namespace,
             output='screen', arguments=[roles], condition=composed,
             parameters=[scenario, {'mode': mode, 'output': bag, 'port': port}]),
        # processes: as `ros2 run` starts each node
        Node(package='timo_sim_node', executable='plant_node', name='timo_plant',
             namespace=namespace, output='screen', condition=processes,
             parameters=[scenario, {'mode': mode, 'start_subscribers': waits,
                                    'start_listeners': listens}]),
        Node(package='timo_controller_node', executable='controller_node',
             name='timo_controller', namespace=namespace, output='screen',
             condition=processes,
             parameters=[scenario, {'start_subscribers': waits, 'start_listeners': listens}]),
        Node(package='timo_recorder', executable='recorder', name='timo_recorder',
             namespace=namespace, output='screen', condition=processes_record,
             parameters=[{'output': bag}]),
        Node(package='timo_live', executable='live_bridge', name='timo_live',
             namespace=namespace, output='screen', condition=processes_live,
             parameters=[{'port': port}]),
    ])
