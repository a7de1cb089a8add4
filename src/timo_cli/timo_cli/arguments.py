"""Command-line values checked before anything starts: ROS names, output paths.

Each check raises :class:`timo_cli.cli.UsageError` (one line, exit status 2).
"""
from __future__ import annotations


def _first_line(error: Exception) -> str:
    return str(error).splitlines()[0].rstrip(':')


def _validated(validate, name: str, text: str, what: str) -> str:
    """``name`` (the ROS name made from the user's ``text``) if rcl's ``validate`` takes it,
    else a UsageError with rcl's reason."""
    from rclpy.exceptions import NameValidationException

    from timo_cli.cli import UsageError
    try:
        validate(name)
    except NameValidationException as error:
        raise UsageError(f'{what} {text!r}: {_first_line(error)}') from None
    return name


def checked_topic(text: str, what: str = 'topic') -> str:
    """The fully qualified name of a topic given as ``text`` (a leading ``/`` is added, as
    ``ros2 topic`` does for names without a namespace).

    :raises timo_cli.cli.UsageError: not a valid ROS topic name (rcl's reason).
    """
    from rclpy.validate_full_topic_name import validate_full_topic_name

    return _validated(validate_full_topic_name, text if text.startswith('/') else '/' + text,
                      text, what)


def checked_namespace(text: str, what: str = 'namespace') -> str:
    """``text`` as an absolute namespace (``arm2`` → ``/arm2``).

    :raises timo_cli.cli.UsageError: not a valid ROS namespace (rcl's reason).
    """
    from rclpy.validate_namespace import validate_namespace

    return _validated(validate_namespace, '/' + text.strip('/') if text.strip('/') else '/',
                      text, what)


def checked_output_file(text: str, option: str = '--out') -> None:
    """An output file that can be written: not a directory, its folder not a file.

    :raises timo_cli.cli.UsageError: naming the option and the reason.
    """
    import os
    from pathlib import Path

    from timo_cli.cli import UsageError
    path = Path(text)
    if path.is_dir():
        raise UsageError(f'{option} {text}: is a directory, not a file name')
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UsageError(f'{option} {text}: {ancestor} is a file, not a folder')
    if not os.access(ancestor, os.W_OK | os.X_OK) or (
            path.exists() and not os.access(path, os.W_OK)):
        raise UsageError(f'{option} {text}: cannot be written (permission denied)')
