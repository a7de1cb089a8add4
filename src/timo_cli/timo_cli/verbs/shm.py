"""``timo shm``: the Fast DDS shared-memory files killed processes leave in /dev/shm.

What ``fastdds shm clean`` of a full Fast DDS install does (no ROS needed), plus the port files
without a lock file that it leaves (see :mod:`timo_msgs_py.fastdds`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_shm_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'shm', help='list or remove the Fast DDS shared-memory files of killed processes',
        description='Fast DDS keeps segments and ports as files in /dev/shm; a killed process '
        'leaves them (9 MB of RAM per twin segment, and stale ports that a later process '
        'reuses at their old capacity). Files of live processes, and files younger than '
        '--min-age, are never touched.')
    verbs = parser.add_subparsers(title='shm verbs', metavar='<shm verb>')
    for name, help_text in (('list', 'list the files of killed processes and their size'),
                            ('clean', 'remove them')):
        verb = verbs.add_parser(name, help=help_text)
        verb.add_argument('--min-age', type=float, default=None, metavar='S',
                          help='leave files younger than S seconds (default 10: a process '
                          'starting now may not hold its lock yet)')
        verb.add_argument('--directory', type=Path, default=None, help=argparse.SUPPRESS)
        verb.set_defaults(func=_clean if name == 'clean' else _list)
    parser.set_defaults(func=lambda args: (parser.print_help(sys.stderr), 2)[1])


def _options(args: argparse.Namespace) -> dict | None:
    from timo_msgs_py import fastdds
    min_age = fastdds.ZOMBIE_MIN_AGE_S if args.min_age is None else args.min_age
    if min_age < 0:
        print(f'timo shm: --min-age = {min_age} must be >= 0', file=sys.stderr)
        return None
    return {'directory': args.directory or fastdds.SHM_DIRECTORY, 'min_age_s': min_age}


def _list(args: argparse.Namespace) -> int:
    from timo_msgs_py import fastdds
    options = _options(args)
    if options is None:
        return 2
    total = 0
    for path in fastdds.zombie_files(**options):
        size = fastdds.file_bytes(path)
        total += size
        print(f'{size / 1e6:8.1f} MB  {path}')
    print(f'total {total / 1e6:.1f} MB')
    return 0


def _clean(args: argparse.Namespace) -> int:
    from timo_msgs_py import fastdds
    options = _options(args)
    if options is None:
        return 2
    removed, held = fastdds.remove_zombies(**options)
    print(f'timo shm clean: removed {removed} files of killed processes ({held / 1e6:.1f} MB) '
          f'from {options["directory"]}')
    return 0
