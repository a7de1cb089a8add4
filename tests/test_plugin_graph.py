"""A user's controller plug-in on the ROS graph: the same bits as ``timo sim`` in both
layouts, and a failing plug-in that stops ``timo twin`` with its reason (issue 25, parts 6-7).

Oracle: the one-process loop (``closed_loop.run_scenario``) with the same scenario and
plug-in; the bag is read by the analysis reader.  Real processes over DDS; nothing mocked.
"""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest
from graph_support import graph_domain
from twin_paths import assert_bag_equals_record, timo_twin

from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import load_scenario

pytestmark = pytest.mark.ros

PLUGIN = '''
import math


class HubPI:
    """A hub PD with an integral term and a tip damper: state that a second run must redo."""

    parameters = {'kp': 30.0, 'kd': {'default': 12.0, 'low': 0.0, 'high': 1000.0,
                                     'unit': 'N m s/rad', 'description': 'hub damping'},
                  'ki': 2.0, 'fail_after': 1e9}

    def __init__(self, params, period):
        self.p = dict(params)
        self.period = period
        self.integral = 0.0

    def step(self, t, y):
        if t >= self.p['fail_after']:
            raise RuntimeError('gain table exhausted')
        e = y[0] - math.pi / 3
        self.integral += self.period * e
        return (-5.0 * y[3], -self.p['kp'] * e - self.p['kd'] * y[1]
                - self.p['ki'] * self.integral, -0.5 * y[7])

    def state(self):
        return {'integral': self.integral}
'''


@pytest.fixture()
def domain(tmp_path: Path):
    yield from graph_domain(tmp_path, stop_timeout=10.0)


@pytest.mark.parametrize('layout', ['composed', 'processes'])
def test_a_plugin_from_a_file_runs_bit_for_bit_on_the_graph(domain, layout) -> None:
    """`timo twin --controller /tmp/.../mine.py:HubPI --set timo_controller.kp=40.0 --record`
    records the measurements and commands of `timo sim` with the same plug-in, bit for bit
    (0.3 s, 601 periods)."""
    env, _, tmp_path = domain
    path = tmp_path / 'outside' / 'mine.py'
    path.parent.mkdir()
    path.write_text(textwrap.dedent(PLUGIN))
    spec = f'{path}:HubPI'
    overrides = ('timo_plant.duration=0.3', 'timo_controller.kp=40.0')
    bag = tmp_path / 'bag'
    proc = timo_twin(env, tmp_path, layout, '--controller', spec, '--record', str(bag),
                     *(a for o in overrides for a in ('--set', o)))
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    reference = run_scenario(load_scenario(None, (f'timo_controller.controller={spec}',
                                                  *overrides)))
    assert reference['controller_state_fields'].tolist() == ['integral']
    assert_bag_equals_record(bag, reference, 600)
    # the gain given acts: another kp is another run
    other = run_scenario(load_scenario(None, (f'timo_controller.controller={spec}',
                                              'timo_plant.duration=0.3')))
    assert not np.array_equal(other['gamma1'], reference['gamma1'])


@pytest.mark.parametrize('layout', ['composed', 'processes'])
def test_a_failing_plugin_stops_timo_twin_with_its_reason(domain, layout) -> None:
    """A plug-in that raises at t = 0.1 s of a 60 s scenario: `timo twin` exits 6 long before
    the scenario's end, its stderr names the plug-in, the exception and the stamp; the
    controller's log says the zero command and the stamp."""
    env, _, tmp_path = domain
    path = tmp_path / 'mine.py'
    path.write_text(textwrap.dedent(PLUGIN))
    proc = timo_twin(env, tmp_path, layout, '--controller', f'{path}:HubPI',
                     '--set', 'timo_plant.duration=60.0',
                     '--set', 'timo_controller.fail_after=0.1', timeout=200)
    assert proc.returncode == 6, proc.stderr[-3000:] + proc.stdout[-2000:]
    assert 'Traceback' not in proc.stderr
    assert 'failed at t = 0.100000 s: step raised RuntimeError: gain table exhausted' in \
        proc.stderr, proc.stderr[-3000:]
    logs = proc.stderr + ''.join(p.read_text() for p in (tmp_path / f'logs_{layout}').glob(
        '*.log'))
    assert 'a zero command was sent for it' in logs


def test_a_spec_that_does_not_load_stops_timo_twin_before_any_node(domain) -> None:
    """Exit 2, one line naming the spec and the reason, and no node log written."""
    env, _, tmp_path = domain
    proc = timo_twin(env, tmp_path, 'processes', '--controller', 'no_such_pkg_xyz.mod:C',
                     timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller 'no_such_pkg_xyz.mod:C'" in lines[0]
    assert "module 'no_such_pkg_xyz.mod' not found" in lines[0]
    assert not list((tmp_path / 'logs_processes').glob('*.log'))
