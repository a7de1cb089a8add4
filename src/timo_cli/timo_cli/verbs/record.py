"""``timo record``: record every twin topic into a rosbag2-compatible MCAP bag (until Ctrl-C)."""
from __future__ import annotations

import argparse
import os


def add_record_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'record', help='record the twin topics into an MCAP bag (rosbag2 layout) until Ctrl-C',
        description='Start the recorder node (timo_recorder): every topic of the twin, '
        'serialized bytes as received, into BAG/BAG_0.mcap (zstd chunks, profile ros2) and '
        'BAG/metadata.yaml, which `ros2 bag info/play` open. log_time = simulation time of '
        'the message stamp, publish_time = receive wall time. Start it before the twin and '
        'give plant and controller start_subscribers:=2 to record from t = 0. SIGINT/SIGTERM '
        'finish the file; after a SIGKILL run `timo bag repair BAG`.')
    parser.add_argument('--output', '-o', metavar='BAG',
                        help='bag directory (default: bags/rosbag2_<date-time>)')
    parser.add_argument('--namespace', metavar='NS', help="the twin's namespace")
    parser.add_argument('--domain', type=int, metavar='ID', help='ROS_DOMAIN_ID to record in')
    parser.add_argument('--chunk-size', type=int, metavar='BYTES',
                        help='close a chunk after this many bytes (default 1 MiB)')
    parser.add_argument('--chunk-interval', type=float, metavar='S',
                        help='close a chunk after this many wall seconds (default 1)')
    parser.add_argument('--cpu-priority', choices=('idle', 'normal'),
                        help='idle (default): SCHED_IDLE, the recorder only takes CPU time the '
                        'twin leaves over; normal: the default scheduling')
    parser.add_argument('--topics', nargs='+', metavar='NAME',
                        help='record only these twin topics (relative names, e.g. '
                        'boundary_state command; default: all, as ros2 bag record -a)')
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if args.domain is not None:
        os.environ['ROS_DOMAIN_ID'] = str(args.domain)
    from timo_recorder import record_node

    ros_args = ['--ros-args']
    if args.output:
        ros_args += ['-p', f'output:={args.output}']
    if args.namespace:
        ros_args += ['-r', f'__ns:={args.namespace}']
    if args.chunk_size is not None:
        ros_args += ['-p', f'chunk_size:={args.chunk_size}']
    if args.chunk_interval is not None:
        ros_args += ['-p', f'chunk_interval:={float(args.chunk_interval)}']
    if args.cpu_priority is not None:
        ros_args += ['-p', f'cpu_priority:={args.cpu_priority}']
    if args.topics:
        ros_args += ['-p', f'topics:={" ".join(args.topics)}']
    return record_node.main(['timo_record'] + ros_args)
