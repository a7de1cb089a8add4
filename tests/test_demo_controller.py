"""`timo demo --controller SPEC` (issue 25, parts 1 and 7): the main job with another
controller, and a plug-in that fails in it.

Oracles: the one-process runs of the same scenario and controller (``batch_loop.run_compiled``
for a built-in with a compiled form, the same bits as the graph); the controller node's own
fault line.  The default demo (the paper's controller, whose metrics must not move) is
``tests/test_demo.py``.  Real processes over DDS, composed layout.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from graph_support import graph_env, next_domain_id

from timo_analysis.analysis import load_bag
from timo_analysis.report import metrics_from_arrays
from timo_offline.batch_loop import run_compiled
from timo_offline.scenario import load_scenario

pytestmark = pytest.mark.ros
DURATION = 'timo_plant.duration=0.4'

BREAKS = '''
import math


class Breaks:
    parameters = {'kp': 8.0}

    def __init__(self, params, period):
        self.kp = params['kp']

    def step(self, t, y):
        if t >= 0.1:
            raise RuntimeError('the law broke')
        return 0.0, -self.kp * (y[0] - math.pi / 3), 0.0
'''


def _demo(out, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'demo', '--out', str(out),
                           *args], capture_output=True, text=True, timeout=timeout,
                          env=graph_env(next_domain_id()))


def test_demo_with_another_controller_records_and_reports_its_runs(tmp_path) -> None:
    """`timo demo --controller pd_boundary`: the closed-loop bag holds the measurements and
    commands of the compiled run of the same scenario with pd_boundary, bit for bit (801
    periods), and the report's closed-loop metrics are that run's; the open loop is the open
    loop's; the summary names the controller."""
    done = _demo(tmp_path, '--controller', 'pd_boundary', '--set', DURATION)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    assert 'controller pd_boundary' in done.stdout
    scenario = load_scenario(None, ('timo_controller.controller=pd_boundary', DURATION))
    report = json.loads((tmp_path / 'paper_report' / 'metrics.json').read_text())
    for label, open_loop in (('open loop', True), ('closed loop', False)):
        arrays = load_bag(tmp_path / f"paper_{label.replace(' ', '_')}").arrays()
        reference = run_compiled(scenario, open_loop=open_loop)
        assert arrays['measurement'].shape == (801, 10)
        assert np.array_equal(arrays['measurement'], reference['measurement']), label
        for name in ('u', 'gamma1', 'gamma2'):
            assert np.array_equal(arrays[name], reference[name]), (label, name)
        expected = metrics_from_arrays(reference, scenario.gains.theta_desired)
        for key in ('tip_deflection_rms_late', 'e_final_abs', 'u_rms', 'gamma1_rms'):
            assert report['runs'][label][key] == pytest.approx(expected[key], rel=1e-12), key
    # another controller: not the paper's run
    paper = run_compiled(load_scenario(None, (DURATION,)))
    assert not np.array_equal(paper['gamma1'], run_compiled(scenario)['gamma1'])


def test_a_failing_plugin_stops_the_demo_with_its_reason(tmp_path) -> None:
    """A plug-in that raises at t = 0.1 s of a 0.5 s run: the lock-step plant then waits for
    a command that never comes, so only the demo's watch on the controller's fault ends it
    (else the test's time-out would): exit 6 with the controller's line (spec, stamp,
    exception), the plant never reached its end, and no bag is taken for a run (both stay in
    .partial)."""
    plugin = tmp_path / 'user' / 'breaks.py'
    plugin.parent.mkdir()
    plugin.write_text(textwrap.dedent(BREAKS))
    out = tmp_path / 'out'
    done = _demo(out, '--controller', f'{plugin}:Breaks', '--set', 'timo_plant.duration=0.5',
                 timeout=200)
    assert done.returncode == 6, done.stdout + done.stderr[-3000:]
    assert 'Traceback' not in done.stderr
    assert (f"timo demo: the controller stopped the run: controller '{plugin}:Breaks' failed "
            'at t = 0.100000 s: step raised RuntimeError: the law broke') in done.stderr
    assert not (out / 'paper_closed_loop').exists() and not (out / 'paper_report').exists()
    logs = ''.join(p.read_text() for p in (out / '.partial').glob('*_logs/*.log'))
    assert 'a zero command was sent for it' in logs
    closed = (out / '.partial' / 'paper_closed_loop_logs')
    assert 'run finished at t = ' not in ''.join(p.read_text() for p in closed.glob('*.log'))
