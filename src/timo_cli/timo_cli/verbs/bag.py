"""``timo bag``: look into and repair the bags ``timo record`` writes (no ROS needed)."""
from __future__ import annotations

import argparse
import json
import sys


def add_bag_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'bag', help='inspect (info) or repair a recorded MCAP bag',
        description='Bags of `timo record`: a directory with <name>_0.mcap and metadata.yaml, '
        'or a bare .mcap file.')
    verbs = parser.add_subparsers(title='bag verbs', metavar='<bag verb>')
    info = verbs.add_parser('info', help='topics, types, counts, QoS, duration, start/end, size '
                            '(the layout of `ros2 bag info`)')
    info.add_argument('bag', metavar='BAG', help='bag directory or .mcap file')
    info.add_argument('--qos', action='store_true', help='also print the offered QoS profiles')
    info.add_argument('--json', action='store_true', help='print the summary as JSON')
    info.set_defaults(func=_info)
    repair = verbs.add_parser(
        'repair', help='rewrite a complete MCAP (summary, indexes) from the readable chunks '
        'of a recording cut short, and rewrite metadata.yaml')
    repair.add_argument('bag', metavar='BAG', help='bag directory or .mcap file')
    repair.add_argument('--no-backup', action='store_true',
                        help='do not keep the original file as <file>.broken')
    repair.set_defaults(func=_repair)
    parser.set_defaults(func=lambda args: (parser.print_help(sys.stderr), 2)[1])


def _info(args: argparse.Namespace) -> int:
    from timo_recorder.bag_reader import BagError, format_info, open_bag
    bag = open_bag(args.bag, strict=False)
    if not bag.mcap:                        # nothing readable: the one line says why
        raise BagError(bag.problem_line())
    summary = bag.summary()
    if args.json:
        print(json.dumps({
            'file': str(summary.path), 'size_bytes': summary.size_bytes,
            'storage_id': summary.storage_id, 'ros_distro': summary.ros_distro,
            'message_count': summary.message_count, 'start_ns': summary.start_ns,
            'end_ns': summary.end_ns, 'duration_ns': summary.duration_ns,
            'complete': summary.has_summary, 'problems': list(summary.problems),
            'topics': {name: {'type': t.type, 'count': t.count, 'qos': t.qos}
                       for name, t in summary.topics.items()}}, indent=2))
    else:
        print(format_info(summary, verbose_qos=args.qos))
    if bag.problems:
        print(f'timo bag info: {bag.problem_line()}', file=sys.stderr)
        return 1
    return 0


def _repair(args: argparse.Namespace) -> int:
    from timo_recorder.repair import repair

    # refusals (not MCAP, empty, foreign, no bag) are BagErrors: one line, exit status 1
    result = repair(args.bag, keep_backup=not args.no_backup)
    if not result.changed:
        print(f'timo bag repair: {result.path}: nothing to repair (it passes every check: '
              f'{result.messages} messages); nothing was changed')
        return 0
    print(f'timo bag repair: {result.path}: {result.messages} messages kept')
    for problem in result.problems:
        print(f'  found: {problem}')
    if result.dropped or result.dropped_unknown_chunks:
        unknown = (f' and {result.dropped_unknown_chunks} damaged chunk(s) of unknown content'
                   if result.dropped_unknown_chunks else '')
        print(f'  dropped {result.dropped_messages} messages it cannot trust{unknown}:')
        for topic, count in sorted(result.dropped.items()):
            print(f'    {topic}  {count}')
    for name, offset in result.cut_at.items():
        print(f'  {name}: read up to byte {offset}; the bytes after it are lost')
    print('  kept:')
    for topic, count in result.counts.items():
        print(f'    {topic}  {count}')
    for backup in result.backups:
        print(f'  the original is kept as {backup}')
    if result.metadata_written:
        print('  metadata.yaml rewritten (custom_data timo_recorder.repair says what was '
              'dropped)')
    return 0
