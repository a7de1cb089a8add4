"""launch/twin.launch.py (no `launch` package on PyPI): it must name the real executables,
node names and scenario file that `timo twin` uses, so the two bringups stay mirrors."""
from __future__ import annotations

import ast
from pathlib import Path

from timo_bringup.twin import EXECUTABLES
from timo_msgs_py import topics
from timo_offline.scenario import PAPER_SCENARIO

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / 'src' / 'timo_bringup' / 'launch' / 'twin.launch.py'


def _console_scripts(package: str) -> set[str]:
    text = (REPO / 'src' / package / 'setup.py').read_text()
    return {line.split('=')[0].strip().strip('\'"') for line in text.splitlines()
            if '= ' in line and ':main' in line and not line.strip().startswith('#')}


def test_launch_file_starts_the_same_nodes_as_timo_twin() -> None:
    tree = ast.parse(LAUNCH.read_text())
    nodes = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, 'id', '') == 'Node':
            kwargs = {k.arg: k.value for k in call.keywords}
            nodes.append({k: v.value for k, v in kwargs.items() if isinstance(v, ast.Constant)})
    assert {(n['package'], n['executable']) for n in nodes} == set(EXECUTABLES.values())
    assert {n['name'] for n in nodes} == {topics.PLANT_NODE, topics.CONTROLLER_NODE}
    for package, executable in EXECUTABLES.values():
        assert executable in _console_scripts(package)
    assert PAPER_SCENARIO.name in LAUNCH.read_text()
    compile(LAUNCH.read_text(), str(LAUNCH), 'exec')
