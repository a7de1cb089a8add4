"""The one-process twin: any of the twin's nodes composed in one process on one executor.

Usage (``ros2 run timo_bringup twin_container`` on a colcon install, ``twin_container`` from
the venv)::

    twin_container [plant] [controller] [recorder] [live] [--ros-args --params-file
                   paper_scenario.yaml -r __ns:=/arm2 -p output:=bags/run1 -p port:=8765 ...]

Roles default to ``plant controller``.  Each node keeps its own name, parameters, services
and topics, exactly as when it runs alone (``ros2 run timo_sim_node plant_node``): the ROS
arguments of the process apply to every node in it, as in any ROS process, so a params file
addresses each node by its section (``/**/timo_plant``, ``/**/timo_controller``,
``/**/timo_recorder``), ``-r __ns:=`` moves the whole twin, and ``-p name:=value`` sets
``name`` on every node that declares it (``-r timo_plant:__ns:=...`` style node-targeted
remaps work as usual).

Why one process: a lock-step period is a round trip plant → controller → plant; across two
processes each hop is a shared-memory delivery and a thread wake-up on another CPU (about
1,800-2,900 cycles/s here), in one process Fast DDS delivers between the nodes' own endpoints
directly, and the whole period runs in one thread (bench/composed.py).  The recorder in the
container takes what the composed nodes publish through the intra-process hand-off
(:mod:`timo_msgs_py.intra`: no DDS delivery), everything else through raw DDS
subscriptions, and writes on a thread of its own through a bounded buffer; the live bridge
(``live``, :mod:`timo_live.bridge`: Foxglove over a WebSocket) takes them the same way.

Stop: SIGINT or SIGTERM ends the loop; the plant and controller publish nothing more (their
executor is shut down), the recorder drains what DDS still holds while their writers exist
(Fast DDS drops a reader's unread samples of a writer that goes away: the run's last
``link_marker``, the one topic of the loop that comes over DDS, was lost in every composed
bag that way), then they are destroyed, then the recorder closes its bag, then the context.  Exit
status: 0, or the first non-zero ``exit_code`` of a node (3 the plant gave up on a silent
controller, 4 the loop diverged, 5 a second plant or controller), 2 for refused parameters.
"""
from __future__ import annotations

import sys
from collections.abc import Sequence

#: The interpreter's switch interval in a real-time container, s (Python's default is 5 ms).
REALTIME_SWITCH_INTERVAL_S = 1e-4
#: The recorder in a real-time container encodes at most 64 messages (~70 µs) every 2 ms, so
#: that its timer never holds a due period long (the loop produces ~10 messages a period).
REALTIME_WRITER_PERIOD_S = 0.002
REALTIME_WRITER_SLICE = 64
#: The roles the container can compose, in the order they are built.
ROLES = ('controller', 'plant', 'recorder', 'live')
DEFAULT_ROLES = ('plant', 'controller')


def parse_roles(argv: Sequence[str]) -> tuple[str, ...]:
    """The roles named before ``--ros-args`` (default :data:`DEFAULT_ROLES`).

    :raises ValueError: an unknown role, naming the allowed ones.
    """
    argv = list(argv)
    if '--ros-args' in argv:
        argv = argv[:argv.index('--ros-args')]
    # a launch substitution may pass them as one argument: 'plant controller' or 'plant,recorder'
    names = [name for a in argv if not a.startswith('-')
             for name in a.replace(',', ' ').split()]
    unknown = [n for n in names if n not in ROLES]
    if unknown:
        raise ValueError(f'unknown role(s) {unknown}: the container composes {list(ROLES)}')
    chosen = set(names) or set(DEFAULT_ROLES)
    return tuple(role for role in ROLES if role in chosen)


def build_nodes(roles: Sequence[str], recorder_overrides=None) -> list:
    """The nodes of ``roles`` (rclpy initialised), the recorder last so that it knows which
    publishers run in this process."""
    nodes = []
    if 'controller' in roles:
        from timo_controller_node.controller_node import ControllerNode
        nodes.append(ControllerNode())
    if 'plant' in roles:
        from timo_sim_node.plant_node import PlantNode
        nodes.append(PlantNode())
    loop_roles = [r for r in roles if r in ('plant', 'controller')]
    if 'recorder' in roles:
        from rclpy.parameter import Parameter

        from timo_recorder.record_node import RecorderNode
        overrides = list(recorder_overrides or [])
        if _realtime(nodes):
            # small, frequent batches: encoding must not hold a due period long
            overrides += [Parameter('writer_period', value=REALTIME_WRITER_PERIOD_S),
                          Parameter('writer_slice', value=REALTIME_WRITER_SLICE)]
        nodes.append(RecorderNode(in_process_roles=loop_roles, parameter_overrides=overrides))
    if 'live' in roles:
        from timo_live.bridge import LiveBridge
        bridge = LiveBridge(in_process_roles=loop_roles)
        bridge.node.timo_close = bridge.close          # shutdown() closes the server with it
        bridge.node.timo_bridge = bridge
        print(bridge.address_text(), flush=True)
        nodes.append(bridge.node)
    return nodes


def _realtime(nodes: list) -> bool:
    """A composed plant runs in real time."""
    return any(getattr(getattr(n, 'settings', None), 'mode', '') == 'realtime' for n in nodes)


def run(roles: Sequence[str], args: list[str] | None = None, until=None,
        recorder_overrides=None, on_started=None) -> int:
    """Init, build the nodes of ``roles``, spin them until a signal, a node's stop or
    ``until()``, then stop them in order; returns the exit status (module docstring).

    :param on_started: called with (nodes, executor) once they are built (``timo twin`` hooks
        its monitor in here).
    """
    import rclpy
    from rclpy.exceptions import ParameterException

    from timo_msgs_py import runtime

    runtime.init(args, signals='flag')
    nodes: list = []
    executor = None
    code = 0
    logger = rclpy.logging.get_logger('twin_container')
    try:
        try:
            nodes = build_nodes(roles, recorder_overrides)
        except (ValueError, TypeError, FileExistsError, ParameterException) as error:
            logger.error(f'invalid parameters: {error}')
            code = 2
            return code
        logger.info(f'composed {", ".join(n.get_fully_qualified_name() for n in nodes)} in '
                    'one process')
        if _realtime(nodes):
            # Another thread of the process (the recorder's writer, the live server's) holds
            # the GIL until it blocks or the switch interval (5 ms by default) forces it to
            # let go: a real-time period must not wait that long.
            sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
        executor = runtime.make_executor()
        for node in nodes:
            executor.add_node(node)
        if on_started is not None:
            on_started(nodes, executor)
        runtime.spin(nodes, until=until, executor=executor)
    finally:
        if executor is not None:
            executor.shutdown()          # no callback of any node runs from here on
        code = shutdown(nodes) or code
        rclpy.try_shutdown()
    return code


def shutdown(nodes: list) -> int:
    """Let the readers of the loop's nodes in other processes acknowledge the end of the run
    (:func:`timo_msgs_py.runtime.flush_publishers`), let each recorder take what DDS still
    holds (on an executor of its own) while the loop's writers exist, destroy the loop's
    nodes, then close each bag; returns the first non-zero exit code of a node."""
    from timo_msgs_py import runtime

    code = 0
    for node in nodes:
        code = code or int(getattr(node, 'exit_code', 0) or 0)
    recorders = [node for node in nodes if hasattr(node, 'finish')]
    bridges = [node for node in nodes if hasattr(node, 'timo_close')]
    loop = [node for node in nodes if node not in recorders and node not in bridges]
    if loop and loop[0].context.ok():
        runtime.stopping(loop)               # the plant's final status
        runtime.flush_publishers(loop)       # readers in other processes get the run's end
    # drained while the loop's writers exist: Fast DDS removes a reader's unread samples of a
    # writer that is destroyed (the run's last link_marker was lost so)
    for node in recorders:
        if node.subscriptions_dds and node.context.ok():
            executor = runtime.make_executor(context=node.context)
            executor.add_node(node)
            try:
                node.drain(executor)
            finally:
                executor.shutdown()
    for node in loop:
        node.destroy_node()
    for node in bridges:
        node.timo_close()
    for node in recorders:
        report = node.finish()
        code = code or (1 if report.get('error') else 0)
        node.destroy_node()
    return code


def main(args: list[str] | None = None) -> int:
    """``twin_container [roles] [--ros-args ...]``."""
    argv = sys.argv[1:] if args is None else list(args)
    try:
        roles = parse_roles(argv)
    except ValueError as error:
        print(f'twin_container: {error}', file=sys.stderr)
        return 2
    return run(roles, [sys.argv[0], *argv] if args is None else ['twin_container', *argv])


if __name__ == '__main__':
    sys.exit(main())
