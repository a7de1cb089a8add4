"""launch/twin.launch.py (no `launch` package on PyPI): it must name the real executables,
node names and scenario file that `timo twin` uses, so the two bringups stay mirrors.

The launch file itself was run with ros2/launch 3.4.3 and ros2/launch_ros 0.26.6 (jazzy
branches, from source) against a colcon install: ``layout:=composed record:=true`` and
``layout:=processes record:=true namespace:=/arm2`` each ran the paper scenario, recorded all
197,6xx messages with 0 drops, and ended cleanly on Ctrl-C (README, "Using on a full ROS 2
Jazzy install").  CI has no `launch`: this test reads the file's structure.
"""
from __future__ import annotations

import ast
from pathlib import Path

from timo_bringup.container import parse_roles
from timo_bringup.twin import EXECUTABLES, TOOLS
from timo_msgs_py import topics
from timo_offline.scenario import PAPER_SCENARIO

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / 'src' / 'timo_bringup' / 'launch' / 'twin.launch.py'


def _console_scripts(package: str) -> set[str]:
    text = (REPO / 'src' / package / 'setup.py').read_text()
    return {line.split('=')[0].strip().strip('\'"') for line in text.splitlines()
            if '= ' in line and ':main' in line and not line.strip().startswith('#')}


def _nodes() -> list[dict]:
    tree = ast.parse(LAUNCH.read_text())
    nodes = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, 'id', '') == 'Node':
            kwargs = {k.arg: k.value for k in call.keywords}
            node = {k: v.value for k, v in kwargs.items() if isinstance(v, ast.Constant)}
            node['condition'] = getattr(kwargs.get('condition'), 'id', None)
            nodes.append(node)
    return nodes


def test_launch_file_starts_the_same_nodes_as_timo_twin() -> None:
    nodes = _nodes()
    by_layout = {}
    for node in nodes:
        by_layout.setdefault(node['condition'], []).append(node)
    # processes: the three executables under their node names, as timo twin starts them
    processes = (by_layout['processes'] + by_layout['processes_record']
                 + by_layout['processes_live'])
    assert {(n['package'], n['executable']) for n in processes} == (
        set(EXECUTABLES.values()) | {TOOLS['recorder'], TOOLS['live']})
    assert {n['name'] for n in processes} == {topics.PLANT_NODE, topics.CONTROLLER_NODE,
                                              'timo_recorder', 'timo_live'}
    # composed: the container, and no name= (it would rename every node of the process)
    (container,) = by_layout['composed']
    assert (container['package'], container['executable']) == TOOLS['container']
    assert 'name' not in container
    for package, executable in [*EXECUTABLES.values(), *TOOLS.values()]:
        assert executable in _console_scripts(package)
    assert PAPER_SCENARIO.name in LAUNCH.read_text()
    compile(LAUNCH.read_text(), str(LAUNCH), 'exec')


def test_the_roles_the_launch_file_passes_are_understood_by_the_container() -> None:
    """The composed Node passes its roles as one substituted argument ('plant controller' or
    'plant controller recorder'): the container splits it."""
    assert "'plant controller' + (' recorder'" in LAUNCH.read_text()
    assert "(' live' if" in LAUNCH.read_text()
    assert parse_roles(['plant controller recorder live']) == (
        'controller', 'plant', 'recorder', 'live')
    assert parse_roles(['plant controller']) == ('controller', 'plant')
    assert parse_roles(['plant controller recorder', '--ros-args', '-r', '__ns:=/a']) == (
        'controller', 'plant', 'recorder')
    assert parse_roles([]) == ('controller', 'plant')
