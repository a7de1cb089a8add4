"""``colcon build`` of ros2_ws gives the install a full ROS 2 Jazzy user would get.

Invariant checked: a plain (not ``--symlink-install``) colcon build of every package under
``ros2_ws/src`` succeeds; each package installs ``share/<pkg>/package.xml`` and its ament index
marker ``share/ament_index/resource_index/packages/<pkg>``; each console script declared in its
``setup.py`` lands at ``install/<pkg>/lib/<pkg>/<exe>`` (where ``ros2 run`` looks); and, with the
environment of ``source install/setup.bash``, ``timo --version`` prints the version written in
``timo_bringup/package.xml`` while the ament index resolves every package into the install.

The build goes to ``tmp_path`` (``--build-base``, ``--install-base``, ``--log-base``), so
parallel runs do not collide and ``ros2_ws/`` is left untouched. It takes a few seconds.
"""

from __future__ import annotations

import os
import runpy
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from unittest import mock

import pytest
import setuptools

from timo_cli import cli

REPO = Path(__file__).resolve().parents[1]
WORKSPACE = REPO / 'ros2_ws'
PACKAGES = cli.PACKAGES
BUILD_TIMEOUT_S = 120.0

pytestmark = pytest.mark.colcon


def declared_console_scripts(package: str) -> list[str]:
    """Names of the console scripts that ``src/<package>/setup.py`` declares."""
    captured: dict = {}
    setup_py = REPO / 'src' / package / 'setup.py'
    cwd = os.getcwd()
    os.chdir(setup_py.parent)
    try:
        with mock.patch.object(setuptools, 'setup', lambda **kwargs: captured.update(kwargs)):
            runpy.run_path(str(setup_py), run_name='__main__')
    finally:
        os.chdir(cwd)
    scripts = captured.get('entry_points', {}).get('console_scripts', [])
    return [spec.split('=')[0].strip() for spec in scripts]


def package_xml_version(package: str) -> str:
    root = ET.parse(REPO / 'src' / package / 'package.xml').getroot()
    return root.findtext('version').strip()


def sourced(install: Path, *command: str) -> subprocess.CompletedProcess[str]:
    """Run ``command`` in bash after ``source install/setup.bash``, from a clean environment.

    Variables that a sourced workspace sets are dropped first, so the result depends only on
    this install (and on the venv's python, which the installed scripts name in their shebang).
    """
    env = {
        key: value
        for key, value in os.environ.items()
        if key not in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'PYTHONPATH')
    }
    return subprocess.run(
        [
            'bash',
            '-c',
            'source "$1/setup.bash" && shift && exec "$@"',
            '_',
            str(install),
            *command,
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60.0,
        check=False,
    )


@pytest.fixture(scope='module')
def install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build ros2_ws into a temporary directory; return its install base."""
    colcon = Path(sys.executable).parent / 'colcon'
    if not colcon.exists():
        colcon = Path(shutil.which('colcon') or 'colcon')
    out = tmp_path_factory.mktemp('colcon')
    env = dict(os.environ, COLCON_HOME=str(out / 'colcon_home'))  # no user defaults.yaml
    result = subprocess.run(
        [
            str(colcon),
            '--log-base',
            str(out / 'log'),
            'build',
            '--build-base',
            str(out / 'build'),
            '--install-base',
            str(out / 'install'),
            '--event-handlers',
            'console_direct-',
            'console_cohesion+',
        ],
        cwd=WORKSPACE,
        env=env,
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT_S,
        check=False,
    )
    assert result.returncode == 0, f'colcon build failed:\n{result.stdout}\n{result.stderr}'
    for package in PACKAGES:
        assert f'Finished <<< {package}' in result.stdout, result.stdout
    return out / 'install'


def test_workspace_sees_every_package() -> None:
    """ros2_ws/src is the repo's src/ (a relative symlink), so colcon finds every package."""
    assert (WORKSPACE / 'src').resolve() == (REPO / 'src').resolve()
    for package in PACKAGES:
        assert (WORKSPACE / 'src' / package / 'package.xml').is_file()


@pytest.mark.parametrize('package', PACKAGES)
def test_share_and_ament_index(install: Path, package: str) -> None:
    """share/<pkg>/package.xml is a real copy, and the ament index marker is installed."""
    package_xml = install / package / 'share' / package / 'package.xml'
    assert package_xml.is_file()
    assert not package_xml.is_symlink(), 'expected a real install, not --symlink-install'
    marker = install / package / 'share' / 'ament_index' / 'resource_index' / 'packages' / package
    assert marker.is_file()


@pytest.mark.parametrize('package', PACKAGES)
def test_executables_where_ros2_run_looks(install: Path, package: str) -> None:
    """Each console script of setup.py is at install/<pkg>/lib/<pkg>/<exe> and executable."""
    for exe in declared_console_scripts(package):
        path = install / package / 'lib' / package / exe
        assert path.is_file(), f'{path} missing'
        assert os.access(path, os.X_OK)


def test_timo_runs_from_the_install(install: Path) -> None:
    """`timo --version` prints package.xml's version; the code and share dirs are the install's."""
    timo = install / 'timo_cli' / 'lib' / 'timo_cli' / 'timo'
    assert timo.is_file()

    version = sourced(install, str(timo), '--version')
    assert version.returncode == 0, version.stderr
    assert version.stdout.split() == ['timo', package_xml_version('timo_cli')]

    where = sourced(install, str(timo), 'info')
    assert where.returncode == 0, where.stdout + where.stderr
    for package in PACKAGES:
        share = install / package / 'share' / package
        assert f'{package}: {share}' in where.stdout.splitlines()

    origin = sourced(
        install, sys.executable, '-c', 'import timo_cli; print(timo_cli.__file__)'
    )
    assert origin.returncode == 0, origin.stderr
    assert Path(origin.stdout.strip()).is_relative_to(install), origin.stdout


def test_bringup_installs_launch_file_and_scenario(install: Path) -> None:
    """`ros2 launch timo_bringup twin.launch.py` and `--params-file` find their files."""
    share = install / 'timo_bringup' / 'share' / 'timo_bringup'
    assert (share / 'launch' / 'twin.launch.py').is_file()
    assert (share / 'config' / 'paper_scenario.yaml').is_file()
    for package, exe in (('timo_sim_node', 'plant_node'),
                         ('timo_controller_node', 'controller_node')):
        assert (install / package / 'lib' / package / exe).is_file()
