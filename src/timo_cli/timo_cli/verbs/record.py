"""``timo record``: record every twin topic into a rosbag2-compatible MCAP bag (until Ctrl-C)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path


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
                        help='normal (default): the default scheduling; idle: SCHED_IDLE, the '
                        'recorder only takes CPU time the twin leaves over (cheaper on a quiet '
                        'machine, starved under load: the bag then says it is incomplete)')
    parser.add_argument('--topics', nargs='+', metavar='NAME',
                        help='record only these twin topics (relative names, e.g. '
                        'boundary_state command; default: all, as ros2 bag record -a)')
    parser.set_defaults(func=_run)


def checked_output(text: str) -> Path:
    """The bag directory to record into, refused before anything starts if recording there
    could overwrite or mix with something: an existing file, a directory that is not empty
    (an earlier recording), or a place that cannot be created.

    :raises timo_cli.cli.UsageError: saying which and why.
    """
    from timo_cli.cli import UsageError
    path = Path(text)
    if path.is_symlink() and not path.exists():
        raise UsageError(f'--output {text}: a dangling symbolic link')
    if path.exists():
        if not path.is_dir():
            raise UsageError(f'--output {text}: is a file, not a bag directory; nothing was '
                             'recorded and the file is unchanged')
        if any(path.iterdir()):
            raise UsageError(f'--output {text}: exists and is not empty (an earlier '
                             'recording?); a recording is never overwritten: choose another '
                             'name')
    ancestor = path.parent if not path.exists() else path
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UsageError(f'--output {text}: {ancestor} is a file, so the bag directory '
                         'cannot be made')
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise UsageError(f'--output {text}: {ancestor} is not writable')
    return path


def _quoted(text: str) -> str:
    """A -p value that rcl reads as this exact string (single-quoted YAML)."""
    return "'" + text.replace("'", "''") + "'"


def _run(args: argparse.Namespace) -> int:
    from timo_cli.cli import UsageError
    from timo_recorder import record_node

    # every check before anything starts (no node, no file)
    if args.domain is not None and not 0 <= args.domain <= 232:
        raise UsageError(f'--domain {args.domain}: a ROS_DOMAIN_ID is 0-232')
    if args.chunk_size is not None and args.chunk_size <= 0:
        raise UsageError(f'--chunk-size {args.chunk_size}: must be > 0 bytes')
    if args.chunk_interval is not None and not args.chunk_interval >= 0:
        raise UsageError(f'--chunk-interval {args.chunk_interval:g}: must be >= 0 s '
                         '(0: by size only)')
    if args.namespace:
        from timo_cli.arguments import checked_namespace
        checked_namespace(args.namespace, '--namespace')
    if args.topics:
        try:
            record_node.topic_selection(' '.join(args.topics))
        except ValueError as error:
            raise UsageError(f'--topics: {error}') from None
    output = checked_output(args.output or record_node.default_output())
    if args.domain is not None:
        os.environ['ROS_DOMAIN_ID'] = str(args.domain)

    ros_args = ['--ros-args', '-p', f'output:={_quoted(str(output))}']
    if args.namespace:
        ros_args += ['-r', f'__ns:={args.namespace}']
    if args.chunk_size is not None:
        ros_args += ['-p', f'chunk_size:={args.chunk_size}']
    if args.chunk_interval is not None:
        ros_args += ['-p', f'chunk_interval:={float(args.chunk_interval)}']
    if args.cpu_priority is not None:
        ros_args += ['-p', f'cpu_priority:={args.cpu_priority}']
    if args.topics:
        ros_args += ['-p', f'topics:={_quoted(" ".join(args.topics))}']
    return record_node.main(['timo_record'] + ros_args)
