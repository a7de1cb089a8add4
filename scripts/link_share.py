"""Link each package's ``data_files`` into a prefix, as ``colcon build --symlink-install`` would.

An editable pip install (PEP 660) puts the Python code on ``sys.path`` but installs none of
``setup.py``'s ``data_files``, so ``ament_index_python`` would not find the packages. This script
reads the ``data_files`` of each ``setup.py`` given (the same list that colcon installs) and
symlinks every file into ``<prefix>/<target dir>/``. Because they are links, edits to
``package.xml``, ``config/*.yaml`` or ``launch/*`` show up without reinstalling; a *new* file
needs ``make setup`` again (the stamp hashes the file list, so it re-runs by itself).

Usage: ``python scripts/link_share.py <prefix> src/<pkg>/setup.py [...]``
"""

from __future__ import annotations

import os
import runpy
import sys
from pathlib import Path
from unittest import mock

import setuptools


def data_files_of(setup_py: Path) -> list[tuple[str, list[str]]]:
    """Return ``data_files`` of a ``setup.py`` without running any command.

    :param setup_py: path to the package's ``setup.py``; globs in it resolve relative to its
        folder, as they do under colcon and pip.
    :return: ``[(target_dir, [source_file, ...]), ...]`` with source paths relative to the folder.
    """
    captured: dict = {}
    cwd = os.getcwd()
    os.chdir(setup_py.parent)
    # setup.py does `from setuptools import setup`; catching the call reads its arguments
    # without running a build.
    try:
        with mock.patch.object(setuptools, 'setup', lambda **kwargs: captured.update(kwargs)):
            runpy.run_path(setup_py.name, run_name='__main__')
    finally:
        os.chdir(cwd)
    return list(captured.get('data_files') or [])


def link(prefix: Path, setup_py: Path) -> int:
    """Symlink one package's data files into ``prefix``; return how many links were made."""
    count = 0
    own_share = prefix / 'share' / setup_py.parent.name
    if own_share.is_dir():
        # Links left by a file that was since removed or renamed would go on being found.
        for path in own_share.rglob('*'):
            if path.is_symlink() and not path.exists():
                path.unlink()
    for target_dir, sources in data_files_of(setup_py):
        if not sources:
            continue
        destination_dir = prefix / target_dir
        destination_dir.mkdir(parents=True, exist_ok=True)
        for source in sources:
            source_path = (setup_py.parent / source).resolve()
            destination = destination_dir / source_path.name
            if destination.is_symlink() or destination.exists():
                destination.unlink()
            destination.symlink_to(source_path)
            count += 1
    return count


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    prefix = Path(argv[0]).resolve()
    for name in argv[1:]:
        setup_py = Path(name).resolve()
        print(f'link_share: {setup_py.parent.name}: {link(prefix, setup_py)} file(s) -> {prefix}')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
