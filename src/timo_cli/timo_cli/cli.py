"""The ``timo`` command line: one entry point, one verb per module.

Usage::

    timo --version        # prints the version of timo_cli
    timo --help           # lists the verbs
    timo <verb> --help    # a verb's own options

Adding a verb
-------------
A verb ``<verb>`` lives in its own module and exposes one function::

    def add_<verb>_parser(subparsers: argparse._SubParsersAction) -> None:
        parser = subparsers.add_parser('<verb>', help='one line shown by timo --help')
        parser.add_argument(...)
        parser.set_defaults(func=_run)   # _run(args: argparse.Namespace) -> int (exit code)

and gets one line in :data:`VERBS` below (``'module:function'``). Keep heavy imports (numba,
rclpy, the cores) inside ``_run`` so that ``timo --help`` and ``timo --version`` stay fast. A
verb listed here whose module cannot be imported stops every ``timo`` command, on purpose: the
colcon build test then fails at once.

Errors
------
A user's mistake is one line and an exit code, never a traceback: a verb raises an exception
that carries an integer ``exit_code`` (:class:`UsageError` here;
:class:`timo_offline.params.ScenarioError` for a scenario or ``--set`` value, 2;
:class:`timo_recorder.bag_reader.BagError` for a bag that cannot be used as it is, 1), and
:func:`main` prints ``timo <verb>: <message>`` on stderr and returns the code.  Any other
exception is a bug and keeps its traceback.  Ctrl-C ends a verb with status 130 and no
traceback.  Exit codes: 0 done, 1 the data or the run failed (a damaged bag, a node that
stopped), 2 the command line or its input files are wrong.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from timo_cli import __version__

#: The twin's ament packages, in dependency order (``timo info`` lists where each is).
PACKAGES: tuple[str, ...] = (
    'timo_msgs_py', 'timo_sim_node', 'timo_controller_node', 'timo_recorder', 'timo_bringup',
    'timo_offline', 'timo_analysis', 'timo_live', 'timo_cli', 'timo_gym',
)

#: The verbs, in the order ``timo --help`` lists them, as ``'module:add_<verb>_parser'``.
VERBS: list[str] = [
    'timo_cli.verbs.sim:add_sim_parser',
    'timo_cli.verbs.stability:add_stability_parser',
    'timo_cli.verbs.sweep:add_sweep_parser',
    'timo_cli.verbs.compare:add_compare_parser',
    'timo_cli.verbs.calibrate:add_calibrate_parser',
    'timo_cli.verbs.twin:add_twin_parser',
    'timo_cli.verbs.record:add_record_parser',
    'timo_cli.verbs.bag:add_bag_parser',
    'timo_cli.verbs.report:add_report_parser',
    'timo_cli.verbs.shadow:add_shadow_parser',
    'timo_cli.verbs.play:add_play_parser',
    'timo_cli.verbs.topic:add_topic_parser',
    'timo_cli.verbs.shm:add_shm_parser',
    'timo_cli.verbs.demo:add_demo_parser',
    'timo_cli.verbs.controller:add_controller_parser',
    'timo_cli.cli:add_info_parser',
]


def add_info_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``timo info``: where the installed packages and their config files are.

    :param subparsers: the object returned by ``ArgumentParser.add_subparsers``.
    """
    parser = subparsers.add_parser(
        'info', help='show the version and where the timo packages are installed'
    )
    parser.set_defaults(func=_run_info)


def _run_info(args: argparse.Namespace) -> int:
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    print(f'timo {__version__}')
    status = 0
    for package in PACKAGES:
        try:
            share = get_package_share_directory(package)
        except (PackageNotFoundError, ValueError) as error:
            # ValueError: AMENT_PREFIX_PATH is unset, so the index cannot be searched at all.
            share = f'NOT FOUND in the ament index ({error})'
            status = 1
        print(f'{package}: {share}')
    return status


class UsageError(ValueError):
    """A mistake on the command line that a verb finds itself (a bad option value, an
    output that would overwrite a recording): printed as one line, exit status 2."""

    exit_code = 2


def _name_commands(parser: argparse.ArgumentParser, prefix: str) -> None:
    """Give every (sub)command's namespace its full name (``timo bag info``) for messages."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                sub.set_defaults(_command=f'{prefix} {name}')
                _name_commands(sub, f'{prefix} {name}')


def build_parser() -> argparse.ArgumentParser:
    """Build the ``timo`` parser with every verb in :data:`VERBS` registered.

    :return: the top-level parser; each verb's namespace carries ``func``.
    """
    parser = argparse.ArgumentParser(
        prog='timo',
        description='Digital twin of a flexible Timoshenko manipulator under boundary robust '
        'adaptive control (ROS 2 Jazzy).',
    )
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    subparsers = parser.add_subparsers(title='verbs', metavar='<verb>')
    for spec in VERBS:
        module_name, function_name = spec.split(':')
        getattr(importlib.import_module(module_name), function_name)(subparsers)
    _name_commands(parser, 'timo')
    return parser


def main(args: Sequence[str] | None = None) -> int:
    """Run ``timo``.

    :param args: the command-line arguments without the program name; ``None`` reads
        ``sys.argv[1:]``.
    :return: the exit code (0 on success).
    """
    parser = build_parser()
    namespace = parser.parse_args(args)
    if not hasattr(namespace, 'func'):
        parser.print_help(sys.stderr)
        return 2
    command = getattr(namespace, '_command', 'timo')
    try:
        code = int(namespace.func(namespace) or 0)
    except KeyboardInterrupt:
        if args is None:                         # the process's own command line: it ends
            _ignore_interrupts_while_ending()
        print(f'{command}: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:                     # `timo bag info BAG | head`: the reader left
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as error:  # noqa: BLE001 - re-raised unless it is a user's mistake
        found = _user_error(error)
        if found is None:
            raise
        code, message = found
        print(f'{command}: {message}', file=sys.stderr)
        return code
    if args is None:
        _ignore_interrupts_while_ending()
    return code


def _ignore_interrupts_while_ending() -> None:
    """The verb is done and the process ends: Ctrl-C is ignored from now on, unless a thread
    that the interpreter waits for is still running (Ctrl-C must still stop a hang there).
    The interpreter's teardown takes ~0.6 s after a verb that loaded numba, SciPy and
    matplotlib (``timo calibrate``), and CPython resets Python-level SIGINT handlers (its own
    included) to the default action before it: a Ctrl-C there killed the process by the
    signal (status −2, no "interrupted" line, even after a whole run).  An ignored signal
    stays ignored."""
    import signal
    import threading

    if all(t.daemon or t is threading.main_thread() for t in threading.enumerate()):
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _user_error(error: Exception) -> tuple[int, str] | None:
    """(exit code, one-line message) of an exception that reports a user's mistake, else
    None (a bug: it keeps its traceback).

    Ours carry an ``exit_code``; rclpy's refusal of a name given on the command line (a
    namespace, a topic, a node name) is one too, whichever verb passed it on.
    """
    code = getattr(error, 'exit_code', None)
    if isinstance(code, int) and not isinstance(code, bool):
        return code, ' '.join(str(error).split('\n'))
    exceptions = sys.modules.get('rclpy.exceptions')
    if exceptions is not None and isinstance(error, exceptions.NameValidationException):
        lines = str(error).splitlines()           # rclpy: reason, the name, a caret
        return 2, ' '.join(line.strip() for line in lines[:2])
    return None


if __name__ == '__main__':
    sys.exit(main())
