"""A user's plug-in in the real controller node (issue 25, parts 1 and 7): its parameters over
ROS (declared with description and range, a refused set keeps the running value), a fault that
leaves the node up until the plant's reset, and a plug-in slower than the period in real time.

Oracles: the plug-in's own declaration (the text written in the file below); the one-process
loop (``closed_loop.run_scenario``) with the same plug-in for the commands; the plant's own
counts in its diagnostics.  Real node processes over DDS, the test's probe node in the domain.
"""
from __future__ import annotations

import math
import textwrap

import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from graph_support import Probe, graph_domain, wait_for_text
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import DescribeParameters, ListParameters
from std_srvs.srv import Trigger

from timo_bringup.twin import start_node
from timo_msgs_py import topics
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import PAPER_SCENARIO, load_scenario

pytestmark = pytest.mark.ros

PLUGIN = '''
import math
import time


class Gated:
    """A hub PD that raises from ``fail_after`` on (s)."""

    parameters = {
        'kp': {'default': 30.0, 'low': 0.0, 'high': 200.0, 'unit': 'N m/rad',
               'description': 'hub stiffness'},
        'kd': 12.0,
        'fail_after': {'default': 1e9, 'low': 0.0, 'description': 'raise from this stamp on'},
    }

    def __init__(self, params, period):
        self.p = dict(params)

    def step(self, t, y):
        if t >= self.p['fail_after']:
            raise RuntimeError('gain table exhausted')
        e = y[0] - math.pi / 3
        return 0.0, -self.p['kp'] * e - self.p['kd'] * y[1], 0.0


class Slow(Gated):
    """40 ms of work for each measurement (4 periods of 10 ms at a real-time factor 0.05)."""

    def step(self, t, y):
        time.sleep(0.04)
        return super().step(t, y)
'''

TC_NS = 500_000


@pytest.fixture()
def domain(tmp_path):
    yield from graph_domain(tmp_path, stop_timeout=10.0)


@pytest.fixture()
def plugin(tmp_path) -> str:
    path = tmp_path / 'user' / 'gated.py'
    path.parent.mkdir()
    path.write_text(textwrap.dedent(PLUGIN))
    return str(path)


def _start(domain, role: str, parameters: dict) -> tuple:
    env, procs, tmp_path = domain
    proc, log = start_node(role, PAPER_SCENARIO, None, parameters, env, tmp_path / 'logs')
    procs.append(proc)
    return proc, log


def test_plugin_parameters_are_declared_validated_and_kept(domain, plugin) -> None:
    """The node declares the plug-in's parameters (and not the paper's gains) with the file's
    description, unit and bounds, as ``ros2 param describe`` shows them; a set outside the
    bounds, a NaN and a string are refused with a reason naming the rule, and the running
    value stays; a valid set is taken."""
    proc, log = _start(domain, 'controller', {'controller': f'{plugin}:Gated'})
    probe = Probe()
    try:
        node = f'/{topics.CONTROLLER_NODE}'
        names = probe.call(ListParameters, f'{node}/list_parameters',
                           ListParameters.Request(), timeout=60.0).result.names
        assert {'kp', 'kd', 'fail_after', 'control_period'} <= set(names)
        assert 'k1' not in names and 'theta_desired' not in names
        described = probe.call(DescribeParameters, f'{node}/describe_parameters',
                               DescribeParameters.Request(names=['kp', 'kd', 'fail_after']),
                               timeout=60.0).descriptors
        kp, kd, fail_after = described
        assert kp.type == kd.type == ParameterType.PARAMETER_DOUBLE
        assert kp.description.startswith('hub stiffness; N m/rad;') and '[0, 200]' in \
            kp.description
        assert [(r.from_value, r.to_value) for r in kp.floating_point_range] == [(0.0, 200.0)]
        assert kd.floating_point_range == []                    # no bounds given
        assert fail_after.description.startswith('raise from this stamp on')
        (bound,) = fail_after.floating_point_range
        assert bound.from_value == 0.0 and bound.to_value > 1e300    # [0, +inf)
        for name, bad, rule in (('kp', 250.0, 'Max: 200.0'), ('kp', -1.0, 'Min: 0.0'),
                                ('kd', math.nan, 'must be a finite float'),
                                ('kp', 'stiff', 'type')):
            result = probe.set_parameter(topics.CONTROLLER_NODE, name, bad)
            assert not result.successful, (name, bad)
            assert rule in result.reason and (name in result.reason or rule == 'type'), \
                result.reason
        assert probe.get_parameter(topics.CONTROLLER_NODE, 'kp') == 30.0
        assert probe.get_parameter(topics.CONTROLLER_NODE, 'kd') == 12.0
        result = probe.set_parameter(topics.CONTROLLER_NODE, 'kp', 50.0)
        assert result.successful, result.reason
        assert probe.get_parameter(topics.CONTROLLER_NODE, 'kp') == 50.0
        assert proc.poll() is None, log.read_text()
    finally:
        probe.destroy()


def test_after_a_fault_the_node_stays_up_and_a_reset_runs_it_again(domain, plugin) -> None:
    """Lock step, 0.3 s: the plug-in raises at t = 0.1 s.  The command for that stamp is zero,
    the controller's diagnostics go to ERROR with the stamp, and it answers nothing more
    while the plant re-sends the next measurement; it stays up.  With ``fail_after`` set
    high (acts at the reset) and the plant's ``reset`` service called, the run starts at
    stamp 0 again and goes to its end: every command is the one-process run's of the same
    plug-in, bit for bit, and the diagnostics are OK with one reset."""
    spec = f'{plugin}:Gated'
    wait = {'start_subscribers': 2}                # the other node and this test's probe
    controller, controller_log = _start(domain, 'controller', {
        'controller': spec, 'fail_after': 0.1, **wait})
    probe = Probe()
    try:
        plant, plant_log = _start(domain, 'plant', {'duration': 0.3, 'resend_interval': 0.05,
                                                    **wait})
        fault_ns = 200 * TC_NS
        assert probe.spin_until(lambda: probe.controller_error is not None, 120.0), \
            controller_log.read_text()[-3000:]
        assert probe.controller_error.startswith(f"controller '{spec}' failed at t = 0.100000 s")
        assert 'gain table exhausted' in probe.controller_error
        # the zero command and the ERROR status travel on two topics: either may come first
        assert probe.spin_until(lambda: fault_ns in probe.commands, 60.0), \
            sorted(probe.commands)[-3:]
        assert list(probe.commands[fault_ns]) == [0.0, 0.0, 0.0]
        # the plant asks again for t = 0.1005 s and gets nothing: the node stopped the run
        assert probe.spin_until(lambda: int(probe.plant_diagnostics.get('resends', 0)) >= 2,
                                60.0), probe.plant_diagnostics
        assert max(probe.commands) == fault_ns
        assert controller.poll() is None and plant.poll() is None
        run = run_scenario(load_scenario(None, (
            f'timo_controller.controller={spec}', 'timo_plant.duration=0.3')))
        reference = [[run['u'][k], run['gamma1'][k], run['gamma2'][k]] for k in range(601)]
        for k in range(200):                              # before the fault: the plug-in's
            assert list(probe.commands[k * TC_NS]) == reference[k], k

        result = probe.set_parameter(topics.CONTROLLER_NODE, 'fail_after', 1e9)
        assert result.successful, result.reason
        answer = probe.call(Trigger, f'/{topics.RESET_SERVICE}', Trigger.Request(),
                            timeout=30.0)
        assert answer.success, answer.message
        final_ns = 600 * TC_NS
        assert probe.spin_until(lambda: final_ns in probe.commands, 120.0), \
            controller_log.read_text()[-3000:]
        for k in range(201, 601):                         # the second run, past the fault
            assert list(probe.commands[k * TC_NS]) == reference[k], k
        assert wait_for_text(plant_log, 'run finished at t = ', 30.0, plant)

        def healthy() -> bool:
            last = probe.last_diagnostics(topics.CONTROLLER_NODE)
            return (last is not None and last[0] == DiagnosticStatus.OK
                    and last[2].get('resets') == '1')
        assert probe.spin_until(healthy, 30.0), probe.last_diagnostics(topics.CONTROLLER_NODE)
        assert controller.poll() is None
    finally:
        probe.destroy()


def test_a_plugin_slower_than_the_period_shows_as_stale_commands(domain, plugin) -> None:
    """Real time at a real-time factor of 0.05 (a period of Tc = 0.5 ms takes 10 ms of wall
    time), 0.1 s: 200 periods in 2 s.  A plug-in that works 40 ms for each measurement
    answers at most ~50 of them, so at least ~150 periods hold a command that does not answer
    the latest measurement (stale) or fall back to zero; the plant counts them in its
    diagnostics and says so in its end-of-run line.  (Two processes at the paper's full speed
    give stale commands on a loaded 2-vCPU machine even for a fast plug-in: a DDS round trip
    can exceed 0.5 ms; a period of 10 ms leaves the slowness to the plug-in.)"""
    wait = {'start_subscribers': 2}
    controller, controller_log = _start(domain, 'controller', {
        'controller': f'{plugin}:Slow', **wait})
    probe = Probe()
    try:
        plant, plant_log = _start(domain, 'plant', {'duration': 0.1, 'mode': 'realtime',
                                                    'real_time_factor': 0.05, **wait})
        assert wait_for_text(plant_log, 'run finished at t = ', 120.0, plant), \
            plant_log.read_text()[-3000:]

        def counted() -> bool:
            values = probe.plant_diagnostics
            return int(values.get('stale_commands', 0)) + int(
                values.get('fallback_periods', 0)) > 0
        assert probe.spin_until(counted, 30.0), probe.plant_diagnostics
        stale = int(probe.plant_diagnostics['stale_commands'])
        fallback = int(probe.plant_diagnostics['fallback_periods'])
        assert stale + fallback >= 100, probe.plant_diagnostics     # of 200 periods
        assert f'{stale} stale commands (' in plant_log.read_text()
        assert controller.poll() is None
    finally:
        probe.destroy()
