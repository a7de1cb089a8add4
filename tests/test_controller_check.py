"""``timo controller check`` on a good plug-in and on bad ones, and a plug-in found through the
entry points of a distribution installed for the test (issue 25, part 5).

Oracle: each bad plug-in is built to break exactly one rule; the check must name that rule
with FAIL (exit 1) and pass the good one (exit 0).
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from timo_cli.verbs.controller import check_controller

GOOD = '''
class Damper:
    parameters = {'kd': {'default': 6.0, 'low': 0.0, 'unit': 'N m s/rad'}, 'kp': 20.0}

    def __init__(self, params, period):
        self.kp, self.kd = params['kp'], params['kd']
        self.n = 0

    def step(self, t, y):
        self.n += 1
        return -2.0 * y[3], -self.kp * (y[0] - 1.0471975511965976) - self.kd * y[1], 0.0

    def state(self):
        return {'n': float(self.n)}
'''

BAD = {
    'instances': '''
class Shared:
    memory = [0.0]                      # one list for every instance

    def __init__(self, params, period):
        pass

    def step(self, t, y):
        self.memory[0] += y[1]
        return 0.0, -20.0 * (y[0] - 1.047) - self.memory[0], 0.0
''',
    'determinism': '''
import random

class Noisy:
    def __init__(self, params, period):
        pass

    def step(self, t, y):
        return 0.0, -20.0 * (y[0] - 1.047) + 1e-9 * random.random(), 0.0
''',
    'paper scenario': '''
class Blows:
    def __init__(self, params, period):
        pass

    def step(self, t, y):
        return (float('inf') if t > 0.05 else 0.0), 0.0, 0.0
''',
}


def _plugin(tmp_path: Path, text: str, name: str = 'plugin.py') -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def _levels(findings) -> dict[str, str]:
    return {topic: level for level, topic, _ in findings}


def test_a_good_plugin_passes(tmp_path) -> None:
    """Every finding ok (no compiled form: a WARN), the cost printed, exit 0 from the CLI."""
    path = _plugin(tmp_path, GOOD)
    findings = check_controller(f'{path}:Damper', duration=0.1)
    levels = _levels(findings)
    assert levels == {'load': 'ok', 'api': 'ok', 'paper scenario': 'ok', 'cost': 'ok',
                      'determinism': 'ok', 'instances': 'ok', 'reset': 'ok',
                      'compiled': 'WARN'}, findings
    proc = subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'controller', 'check',
                           f'{path}:Damper', '--duration', '0.05'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'µs per period' in proc.stdout


@pytest.mark.parametrize('rule', sorted(BAD))
def test_a_bad_plugin_fails_on_its_rule(tmp_path, rule) -> None:
    path = _plugin(tmp_path, BAD[rule])
    cls = BAD[rule].split('class ')[1].split(':')[0]
    findings = check_controller(f'{path}:{cls}', duration=0.1)
    assert _levels(findings).get(rule) == 'FAIL', findings
    proc = subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'controller', 'check',
                           f'{path}:{cls}', '--duration', '0.1'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and f'FAIL {rule}: ' in proc.stdout, proc.stdout


def test_a_spec_that_does_not_load_is_one_failed_finding(tmp_path) -> None:
    path = _plugin(tmp_path, 'class X:\n    def step(self, t, y)\n')
    findings = check_controller(f'{path}:X')
    assert [(level, topic) for level, topic, _ in findings] == [('FAIL', 'load')]
    assert 'syntax error at' in findings[0][2]


def test_the_paper_compiled_and_python_agree_in_the_check() -> None:
    """The paper's controller through the check: its compiled form equals its Python form."""
    findings = check_controller('paper', duration=0.05)
    assert _levels(findings)['compiled'] == 'ok', findings
    assert all(level == 'ok' for level, _, _ in findings), findings


def test_an_entry_point_plugin_of_an_installed_distribution(tmp_path) -> None:
    """A distribution installed for the test (a package and its .dist-info with an
    entry_points.txt, on PYTHONPATH) registers 'damper' in timo.controllers: `timo sim
    --controller damper` finds it by its short name and runs it as the file spec runs it."""
    site = tmp_path / 'site'
    (site / 'my_ctrl').mkdir(parents=True)
    (site / 'my_ctrl' / '__init__.py').write_text(textwrap.dedent(GOOD))
    info = site / 'my_ctrl-1.0.dist-info'
    info.mkdir()
    (info / 'METADATA').write_text('Metadata-Version: 2.1\nName: my-ctrl\nVersion: 1.0\n')
    (info / 'entry_points.txt').write_text('[timo.controllers]\ndamper = my_ctrl:Damper\n')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(site), *filter(None, [os.environ.get('PYTHONPATH')])]))
    outputs = []
    for spec in ('damper', f'{_plugin(tmp_path, GOOD)}:Damper'):
        out = tmp_path / f'{len(outputs)}.npz'
        proc = subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'sim', '--controller',
                               spec, '--set', 'timo_plant.duration=0.2', '--set',
                               'timo_controller.kp=25.0', '--out', str(out), '--quiet'],
                              env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        outputs.append(np.load(out))
    assert str(outputs[0]['controller']) == 'damper'
    for name in ('measurement', 'u', 'gamma1', 'gamma2', 'controller_state'):
        assert np.array_equal(outputs[0][name], outputs[1][name]), name
    listed = subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'controller', 'list'],
                            env=env, capture_output=True, text=True, timeout=60)
    assert 'damper' in listed.stdout and 'my_ctrl:Damper' in listed.stdout
