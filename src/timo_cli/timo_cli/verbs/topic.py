"""``timo topic list|echo|hz``: ``ros2 topic`` for a pip-only host (same output conventions).

* ``list [-t]``: one fully qualified name per line, sorted; ``-t`` appends ``[pkg/msg/Type]``.
* ``echo TOPIC``: each message as YAML (``rosidl_runtime_py.convert.message_to_yaml``'s format:
  fields in order, nested mappings, arrays as ``- value`` lists, strings and arrays truncated
  at 128 by default) followed by ``---``; ``--csv`` prints one comma-separated line instead.
* ``hz TOPIC``: once a second ``average rate: X\\n\\tmin: Xs max: Xs std dev: Xs window: N``
  over the last ``--window`` inter-arrival times (wall clock).

echo and hz find the topic's type in the ROS graph (``get_topic_names_and_types``) and wait for
it to appear, like ``ros2 topic``.  The YAML/CSV conversion (:func:`message_to_yaml`,
:func:`message_to_csv`) is rosidl_runtime_py's, re-implemented because the pip-only venv does
not ship rosidl_runtime_py.
"""
from __future__ import annotations

import argparse
import array
import math
import os
import sys
import time
from collections import OrderedDict, deque

DEFAULT_TRUNCATE_LENGTH = 128


def add_topic_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'topic', help='inspect the ROS graph: list topics, echo messages, measure rates',
        description='ros2 topic list/echo/hz without the ros2 command.')
    verbs = parser.add_subparsers(title='topic verbs', metavar='<verb>')

    listing = verbs.add_parser('list', help='print the topics of the graph')
    listing.add_argument('-t', '--show-types', action='store_true',
                         help='append the type of each topic')
    listing.add_argument('-c', '--count-topics', action='store_true',
                         help='print only the number of topics')
    listing.add_argument('--include-hidden-topics', action='store_true',
                         help='also list hidden topics (a name component starting with _)')
    listing.add_argument('--spin-time', type=float, default=0.5, metavar='S',
                         help='seconds to wait for discovery at least (default 0.5)')
    listing.add_argument('--max-wait', type=float, default=3.0, metavar='S',
                         help='while no other node is discovered, wait up to S seconds '
                         '(default 3)')
    listing.set_defaults(func=_run_list)

    echo = verbs.add_parser('echo', help='print the messages of a topic as YAML')
    echo.add_argument('topic_name', metavar='TOPIC')
    echo.add_argument('message_type', nargs='?', default=None,
                      help='type (pkg/msg/Type); default: found in the graph')
    echo.add_argument('--once', action='store_true', help='print one message and exit')
    echo.add_argument('-n', '--count', type=int, default=None, metavar='N',
                      help='print N messages and exit')
    echo.add_argument('--csv', action='store_true', help='one comma-separated line per message')
    echo.add_argument('--field', default=None, metavar='a.b',
                      help='print only this field of each message')
    echo.add_argument('--flow-style', action='store_true', help='YAML flow style')
    echo.add_argument('--no-arr', action='store_true', help='do not print array contents')
    echo.add_argument('--no-str', action='store_true', help='do not print string contents')
    length = echo.add_mutually_exclusive_group()
    length.add_argument('-l', '--truncate-length', type=int, default=DEFAULT_TRUNCATE_LENGTH,
                        help=f'truncate arrays and strings at this length '
                        f'(default {DEFAULT_TRUNCATE_LENGTH})')
    length.add_argument('--full-length', '-f', action='store_true',
                        help='never truncate')
    echo.add_argument('--qos-depth', type=int, default=100, metavar='N')
    echo.add_argument('--timeout', type=float, default=None, metavar='S',
                      help='exit with status 1 if no message arrives within S seconds')
    echo.set_defaults(func=_run_echo)

    hz = verbs.add_parser('hz', help='print the rate at which a topic is published')
    hz.add_argument('topic_name', metavar='TOPIC')
    hz.add_argument('-w', '--window', type=int, default=10000, metavar='N',
                    help='window of inter-arrival times (default 10000)')
    hz.add_argument('--timeout', type=float, default=None, metavar='S',
                    help='exit with status 1 if no rate could be measured within S seconds')
    hz.set_defaults(func=_run_hz)

    parser.set_defaults(func=lambda args: (parser.print_help(sys.stderr), 2)[1])


# --- message conversion (rosidl_runtime_py.convert's format) ------------------------------

def _abbreviate(value, field_type) -> str:
    type_name = getattr(field_type, 'typename', None) or type(field_type).__name__
    inner = getattr(field_type, 'value_type', None)
    if inner is not None:
        type_name = getattr(inner, 'typename', None) or '/'.join(
            list(getattr(inner, 'namespaces', [])) + [getattr(inner, 'name', '')])
    return f'<array type: {type_name}[{len(value)}]>' if hasattr(field_type, 'size') \
        and not hasattr(field_type, 'maximum_size') else \
        f'<sequence type: {type_name}, length: {len(value)}>'


def _convert_value(value, field_type=None, truncate_length=None, no_arr=False, no_str=False):
    import numpy
    if isinstance(value, bytes):
        if truncate_length is not None and len(value) > truncate_length:
            value = ''.join(chr(c) for c in value[:truncate_length]) + '...'
        else:
            value = ''.join(chr(c) for c in value)
    elif isinstance(value, str):
        if no_str:
            return '<string length: <' + str(len(value)) + '>>'
        if truncate_length is not None and len(value) > truncate_length:
            value = value[:truncate_length] + '...'
    elif isinstance(value, (array.array, numpy.ndarray)):
        if no_arr and field_type is not None:
            return _abbreviate(value, field_type)
        if truncate_length is not None and len(value) > truncate_length:
            value = value[:truncate_length].tolist() + ['...']
        else:
            value = value.tolist()
    elif isinstance(value, (list, tuple)):
        if no_arr and field_type is not None:
            return _abbreviate(value, field_type)
        if truncate_length is not None and len(value) > truncate_length:
            value = [_convert_value(v, None, truncate_length, no_arr, no_str)
                     for v in value[:truncate_length]] + ['...']
        else:
            value = [_convert_value(v, None, truncate_length, no_arr, no_str) for v in value]
        value = value if isinstance(value, list) else list(value)
    elif isinstance(value, dict):
        value = OrderedDict((k, _convert_value(v, None, truncate_length, no_arr, no_str))
                            for k, v in value.items())
    elif isinstance(value, numpy.generic):
        value = value.item()
    elif hasattr(value, '__slots__'):
        value = message_to_ordereddict(value, truncate_length=truncate_length, no_arr=no_arr,
                                       no_str=no_str)
    return value


def _fields(msg) -> list[tuple[str, object]]:
    """(field name, rosidl field type) in definition order."""
    names = list(msg.get_fields_and_field_types())
    types = list(getattr(msg, 'SLOT_TYPES', ()))
    types += [None] * (len(names) - len(types))
    return list(zip(names, types[:len(names)], strict=True))


def message_to_ordereddict(msg, *, truncate_length=None, no_arr=False, no_str=False):
    """The message as an OrderedDict of its fields (in definition order), recursively."""
    result = OrderedDict()
    for name, field_type in _fields(msg):
        result[name] = _convert_value(getattr(msg, name), field_type, truncate_length, no_arr,
                                      no_str)
    return result


_REPRESENTER_REGISTERED = False


def _represent_ordereddict(dumper, data):
    import yaml
    items = [(dumper.represent_data(k), dumper.represent_data(v)) for k, v in data.items()]
    return yaml.nodes.MappingNode('tag:yaml.org,2002:map', items)


def message_to_yaml(msg, *, truncate_length=None, no_arr=False, no_str=False,
                    flow_style=False) -> str:
    """The message as ``ros2 topic echo`` prints it (rosidl_runtime_py's message_to_yaml)."""
    import yaml
    global _REPRESENTER_REGISTERED
    if not _REPRESENTER_REGISTERED:
        yaml.add_representer(OrderedDict, _represent_ordereddict)
        _REPRESENTER_REGISTERED = True
    value = _convert_value(msg, None, truncate_length, no_arr, no_str) \
        if not hasattr(msg, '__slots__') else \
        message_to_ordereddict(msg, truncate_length=truncate_length, no_arr=no_arr,
                               no_str=no_str)
    return yaml.dump(value, allow_unicode=True, width=sys.maxsize,
                     default_flow_style=flow_style)


def message_to_csv(msg, *, truncate_length=None, no_arr=False, no_str=False) -> str:
    """The message's values flattened into one comma-separated line (rosidl_runtime_py's)."""
    import numpy

    def to_string(value, field_type=None) -> str:
        if isinstance(value, (list, tuple, array.array, numpy.ndarray)):
            if no_arr and field_type is not None:
                return _abbreviate(value, field_type)
            parts = []
            for i, item in enumerate(value):
                if truncate_length is not None and i >= truncate_length:
                    parts.append('...')
                    break
                parts.append(to_string(item))
            return ','.join(parts)
        if isinstance(value, (bool, bytes, float, int, str, numpy.number)):
            if no_str and isinstance(value, str):
                return '<string length: <' + str(len(value)) + '>>'
            if isinstance(value, (bytes, str)) and truncate_length is not None \
                    and len(value) > truncate_length:
                value = value[:truncate_length] + (b'...' if isinstance(value, bytes) else '...')
            return str(value)
        return message_to_csv(value, truncate_length=truncate_length, no_arr=no_arr,
                              no_str=no_str)

    parts = []
    for name, field_type in _fields(msg):
        parts.append(to_string(getattr(msg, name), field_type))
    return ','.join(parts)


# --- hz -----------------------------------------------------------------------------------

class RateWindow:
    """Inter-arrival times (ns) over a window, summarised like ``ros2 topic hz``."""

    def __init__(self, window: int = 10000) -> None:
        self.deltas: deque[int] = deque(maxlen=max(window, 1))
        self.last: int | None = None
        self.count = 0
        self._reported = 0

    def tick(self, now_ns: int) -> None:
        if self.last is not None:
            self.deltas.append(now_ns - self.last)
        self.last = now_ns
        self.count += 1

    def summary(self) -> tuple[float, float, float, float, int] | None:
        """(rate Hz, min s, max s, std dev s, window) or None without new deltas."""
        if not self.deltas or self.count == self._reported:
            return None
        self._reported = self.count
        n = len(self.deltas)
        mean = sum(self.deltas) / n
        rate = 1e9 / mean if mean > 0 else 0.0
        std = math.sqrt(sum((d - mean) ** 2 for d in self.deltas) / n)
        return rate, min(self.deltas) * 1e-9, max(self.deltas) * 1e-9, std * 1e-9, n

    @staticmethod
    def format(summary) -> str:
        rate, low, high, std, n = summary
        return (f'average rate: {rate:.3f}\n\tmin: {low:.3f}s max: {high:.3f}s '
                f'std dev: {std:.5f}s window: {n}')


# --- graph helpers --------------------------------------------------------------------------

def _hidden(name: str) -> bool:
    return any(part.startswith('_') for part in name.split('/') if part)


def _node():
    import rclpy

    from timo_msgs_py import runtime
    runtime.init()
    return rclpy.create_node(f'_timo_topic_{os.getpid()}', start_parameter_services=False)


def _close(node) -> None:
    import rclpy
    node.destroy_node()
    rclpy.try_shutdown()


def _absolute(name: str) -> str:
    return name if name.startswith('/') else '/' + name


def wait_for_type(node, topic: str, timeout: float | None = None) -> str | None:
    """The type of ``topic`` as the graph reports it, waiting for it to appear."""
    deadline = None if timeout is None else time.monotonic() + timeout
    warned_at = time.monotonic() + 1.0
    warned = False
    while node.context.ok():
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        if not warned and time.monotonic() > warned_at:
            print(f'WARNING: topic [{topic}] does not appear to be published yet',
                  file=sys.stderr, flush=True)
            warned = True
        if deadline is not None and time.monotonic() > deadline:
            return None
        time.sleep(0.05)
    return None


def discover_topics(node, spin_time: float = 0.5, max_wait: float = 3.0,
                    settle: float = 0.3) -> list[tuple[str, list[str]]]:
    """The graph's topics once discovery has settled: at least ``spin_time`` seconds, longer
    (up to ``max_wait``) while no other node is known, and until the list has not changed for
    ``settle`` seconds (no ros2 daemon keeps a warm graph cache here)."""
    start = time.monotonic()
    own = (node.get_name(), node.get_namespace())
    last, changed = None, start
    while True:
        now = time.monotonic()
        current = sorted((name, list(types)) for name, types in node.get_topic_names_and_types())
        if current != last:
            last, changed = current, now
        others = [n for n in node.get_node_names_and_namespaces() if tuple(n) != own]
        elapsed = now - start
        if elapsed >= max(max_wait, spin_time):
            return current
        if elapsed >= spin_time and others and now - changed >= settle:
            return current
        time.sleep(0.05)


def echo_qos(node, topic: str, depth: int):
    """Like ros2 topic echo: reliable / transient-local only if every publisher offers it."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE)
    infos = node.get_publishers_info_by_topic(topic)
    if infos:
        if all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos):
            qos.reliability = ReliabilityPolicy.RELIABLE
        if all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return qos


# --- verbs ----------------------------------------------------------------------------------

def _check_field(cls, field: str | None) -> None:
    """``--field a.b`` must name a field of the message type (else the subscription's
    callback would fail at the first message).

    :raises ValueError: naming the type and the missing field.
    """
    value = cls()
    for name in (field.split('.') if field else []):
        if name.startswith('_') or not hasattr(value, name) or callable(getattr(value, name)):
            raise ValueError(f'--field {field}: {type(value).__name__} has no field {name!r}')
        value = getattr(value, name)


def _run_list(args: argparse.Namespace) -> int:
    node = _node()
    try:
        topics = sorted(discover_topics(node, args.spin_time, args.max_wait))
        if not args.include_hidden_topics:
            topics = [(name, types) for name, types in topics if not _hidden(name)]
        if args.count_topics:
            print(len(topics))
        for name, types in ([] if args.count_topics else topics):
            print(f'{name} [{", ".join(types)}]' if args.show_types else name)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        _close(node)


def _run_echo(args: argparse.Namespace) -> int:
    import rclpy

    from timo_cli.arguments import checked_topic
    from timo_cli.cli import UsageError
    from timo_recorder.replay import message_class
    topic = checked_topic(args.topic_name)
    limit = 1 if args.once else args.count
    if limit is not None and limit < 1:
        raise UsageError(f'--count {limit}: must be >= 1')
    if args.message_type is not None:
        try:
            _check_field(message_class(args.message_type), args.field)
        except ValueError as error:
            raise UsageError(str(error)) from None
    truncate = None if args.full_length else args.truncate_length
    node = _node()
    printed = 0
    try:
        type_name = args.message_type or wait_for_type(node, topic, args.timeout)
        if type_name is None:
            print(f'timo topic echo: no topic {topic} in the graph', file=sys.stderr)
            return 1
        try:
            cls = message_class(type_name)
        except ValueError as error:
            print(f'timo topic echo: {error}', file=sys.stderr)
            return 1
        try:
            _check_field(cls, args.field)
        except ValueError as error:
            raise UsageError(str(error)) from None
        fields = args.field.split('.') if args.field else []

        def on_message(msg) -> None:
            nonlocal printed
            if limit is not None and printed >= limit:
                return
            for name in fields:
                msg = getattr(msg, name)
            if args.csv:
                text = message_to_csv(msg, truncate_length=truncate, no_arr=args.no_arr,
                                      no_str=args.no_str) if hasattr(msg, '__slots__') \
                    else str(_convert_value(msg, None, truncate))
            else:
                text = message_to_yaml(msg, truncate_length=truncate, no_arr=args.no_arr,
                                       no_str=args.no_str, flow_style=args.flow_style) + '---'
            print(text, flush=True)
            printed += 1

        node.create_subscription(cls, topic, on_message,
                                 echo_qos(node, topic, max(args.qos_depth, 1)))
        executor = rclpy.executors.SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        deadline = None if args.timeout is None else time.monotonic() + args.timeout
        while node.context.ok() and (limit is None or printed < limit):
            executor.spin_once(timeout_sec=0.1)
            if printed == 0 and deadline is not None and time.monotonic() > deadline:
                print(f'timo topic echo: no message on {topic} within {args.timeout:g} s',
                      file=sys.stderr)
                return 1
        return 0
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:
        return 0
    finally:
        _close(node)


def _run_hz(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.qos import qos_profile_sensor_data

    from timo_cli.arguments import checked_topic
    from timo_recorder.replay import message_class
    topic = checked_topic(args.topic_name)
    node = _node()
    try:
        type_name = wait_for_type(node, topic, args.timeout)
        if type_name is None:
            print(f'timo topic hz: no topic {topic} in the graph', file=sys.stderr)
            return 1
        window = RateWindow(args.window)
        node.create_subscription(message_class(type_name), topic,
                                 lambda _: window.tick(time.monotonic_ns()),
                                 qos_profile_sensor_data, raw=True)
        executor = rclpy.executors.SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        started = time.monotonic()
        next_print = started + 1.0
        reported = False
        while node.context.ok():
            executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if now >= next_print:
                next_print = now + 1.0
                summary = window.summary()
                if summary is not None:
                    print(RateWindow.format(summary), flush=True)
                    reported = True
            if not reported and args.timeout is not None and now - started > args.timeout:
                print(f'timo topic hz: no rate on {topic} within {args.timeout:g} s',
                      file=sys.stderr)
                return 1
        return 0
    except (KeyboardInterrupt, BrokenPipeError):
        return 0
    finally:
        _close(node)
