"""The controller plug-in API (timo_controller_node.plugins): loading, parameters, the checks
around a running plug-in, and the paper's controller as a plug-in.

Oracles: the paper's laws called directly (``core.laws.update``, ``core.compiled.update_into``)
give the bits the plug-in must give; a plug-in's failure is one line naming the spec and the
reason.
"""
from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest

from timo_controller_node import plugins
from timo_controller_node.core import ControllerGains, initial_state, update
from timo_controller_node.core.compiled import (
    gains_vector,
    paper_initial_vector,
    paper_parameter_vector,
    paper_step,
    update_into,
)
from timo_controller_node.plugins import (
    Controller,
    ControllerFault,
    PaperController,
    PluginError,
    load_controller,
    parameter_specs,
    validate_parameters,
)

GOOD = '''
class Good:
    parameters = {'kp': 8.0, 'kd': {'default': 6.0, 'low': 0.0, 'high': 100.0,
                                    'unit': 'N m s/rad', 'description': 'hub damping'}}

    def __init__(self, params, period):
        self.kp, self.kd, self.period = params['kp'], params['kd'], period
        self.n = 0

    def step(self, t, measurement):
        self.n += 1
        return 0.0, -self.kp * (measurement[0] - 1.0) - self.kd * measurement[1], 0.0

    def state(self):
        return {'n': float(self.n)}
'''


def _write(tmp_path, text: str, name: str = 'mine.py') -> str:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return str(path)


def test_paper_is_the_registered_default() -> None:
    """The short name 'paper' resolves through the entry-point group to PaperController."""
    assert plugins.available_controllers()['paper'] == \
        'timo_controller_node.plugins:PaperController'
    assert load_controller('paper') is PaperController
    assert load_controller('timo_controller_node.plugins:PaperController') is PaperController


def test_file_spec_loads_and_validates(tmp_path) -> None:
    """A class from a file outside the repo, its rich and plain parameter specs, the values."""
    cls = load_controller(_write(tmp_path, GOOD) + ':Good')
    specs = parameter_specs(cls)
    assert specs['kp'] == plugins.ParameterSpec('kp', 8.0)
    assert specs['kd'].low == 0.0 and specs['kd'].high == 100.0 and specs['kd'].unit
    assert validate_parameters(specs, {'kp': 3}) == {'kp': 3.0, 'kd': 6.0}
    with pytest.raises(ValueError, match=r'kd = 200.0 is out of range: must be a finite '
                                         r'float in \[0, 100\]'):
        validate_parameters(specs, {'kd': 200.0})
    with pytest.raises(ValueError, match='kp = nan is out of range'):
        validate_parameters(specs, {'kp': math.nan})
    with pytest.raises(ValueError, match=r'kpp is not a parameter .*did you mean kp'):
        validate_parameters(specs, {'kpp': 1.0})
    with pytest.raises(ValueError, match="kp = 'x' is refused"):
        validate_parameters(specs, {'kp': 'x'})
    ctrl = Controller(str(tmp_path / 'mine.py') + ':Good', {'kp': 2.0}, 1e-3)
    assert ctrl.checked_step(0.0, np.arange(10.0)) == (0.0, 2.0 - 6.0, 0.0)   # -kp (0 - 1) - kd 1
    assert ctrl.state() == {'n': 1.0}
    ctrl.reset()                      # no reset(): a new instance
    assert ctrl.state() == {'n': 0.0}


@pytest.mark.parametrize(('text', 'spec_tail', 'reason'), [
    (GOOD, ':Missing', r"no class 'Missing' in .*mine\.py"),
    (GOOD, ':good', r"no class 'good' .*did you mean 'Good'"),
    ('def f(:\n', ':Good', r'syntax error at .*mine\.py:1'),
    ('import not_a_module_xyz\n', ':Good', r"ModuleNotFoundError: No module named "
                                           r"'not_a_module_xyz'"),
    ('class Good:\n    pass\n', ':Good', r'has no step\(t, measurement\)'),
    ('class Good:\n    def step(self, t):\n        return 0, 0, 0\n', ':Good',
     r'does not match step\(self, t, measurement\)'),
    ('class Good:\n    parameters = [1.0]\n    def step(self, t, y):\n        pass\n', ':Good',
     'parameters must be a mapping'),
    ("class Good:\n    parameters = {'kp': 'high'}\n    def step(self, t, y):\n        pass\n",
     ':Good', "default 'high' is not a float"),
    ("class Good:\n    parameters = {'kp': {'default': 5.0, 'high': 1.0}}\n"
     "    def step(self, t, y):\n        pass\n", ':Good', 'default kp = 5.0 is out of range'),
    ("class Good:\n    parameters = {'controller': 1.0}\n    def step(self, t, y):\n"
     "        pass\n", ':Good', "'controller' is reserved"),
])
def test_load_failures_are_one_line(tmp_path, text, spec_tail, reason) -> None:
    """Every way a spec fails to load is a PluginError (exit 2) naming the spec and why."""
    spec = _write(tmp_path, text) + spec_tail
    with pytest.raises(PluginError, match=reason) as caught:
        load_controller(spec)
    assert caught.value.exit_code == 2
    assert '\n' not in str(caught.value) and repr(spec) in str(caught.value)


@pytest.mark.parametrize(('spec', 'reason'), [
    ('no_such_pkg_xyz.mod:C', "module 'no_such_pkg_xyz.mod' not found"),
    ('timo_controller_node.plugins:Nope', "no class 'Nope'"),
    ('papr', "no controller named 'papr' .*did you mean 'paper'"),
    ('missing/file.py:C', "no such file 'missing/file.py'"),
])
def test_spec_failures(spec, reason) -> None:
    with pytest.raises(PluginError, match=reason):
        load_controller(spec)


def test_runtime_faults_are_named(tmp_path) -> None:
    """step raising, returning the wrong shape or a non-finite command: ControllerFault with
    the spec, the stamp and the reason."""
    spec = _write(tmp_path, '''
        import math
        class Bad:
            def __init__(self, params, period):
                self.mode = 'raise'
            def step(self, t, y):
                if self.mode == 'raise':
                    raise ZeroDivisionError('boom')
                if self.mode == 'shape':
                    return (1.0, 2.0)
                return (math.nan, 0.0, 0.0)
        ''') + ':Bad'
    ctrl = Controller(spec, {}, 5e-4)
    with pytest.raises(ControllerFault, match=r'failed at t = 0\.250000 s: step raised '
                                              r'ZeroDivisionError: boom \(.*mine\.py:8\)'):
        ctrl.checked_step(0.25, np.zeros(10))
    ctrl.impl.mode = 'shape'
    with pytest.raises(ControllerFault, match=r'step returned \(1\.0, 2\.0\): expected 3 real'):
        ctrl.checked_step(0.5, np.zeros(10))
    ctrl.impl.mode = 'nan'
    assert math.isnan(ctrl.step(0.5, np.zeros(10))[0])      # step alone does not judge
    with pytest.raises(ControllerFault, match='not finite'):
        ctrl.checked_step(0.5, np.zeros(10))


def _measurements(count: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    return rng.normal(scale=0.3, size=(count, 10))


def test_paper_plugin_is_the_laws_bit_for_bit() -> None:
    """PaperController.step over 200 samples = core.laws.update (commands and estimates);
    state() carries the estimates used in the command, then e, ζ."""
    gains = ControllerGains(k_hat0=0.3, project_inertia_estimates=True)
    ctrl = Controller('paper', {'k_hat0': 0.3, 'project_inertia_estimates': True},
                      gains.control_period)
    state = initial_state(gains)
    for k, y in enumerate(_measurements(200)):
        command, new, diagnostics = update(state, y, gains, gains.control_period)
        assert ctrl.checked_step(k * 5e-4, y) == command
        assert list(ctrl.state().values()) == [*state, *diagnostics]
        state = new


def test_paper_compiled_step_is_update_into_bit_for_bit() -> None:
    """core.compiled.paper_step (the plug-in protocol) = update_into, sample by sample."""
    gains = ControllerGains(d1_hat0=0.2, adaptation_gain1=(2.0, 0.5))
    x = paper_initial_vector(gains)
    p = paper_parameter_vector(gains)
    state = np.array(initial_state(gains))
    g = gains_vector(gains)
    u, c, diag = np.zeros(3), np.zeros(3), np.zeros(4)
    for y in _measurements(200):
        used = state.copy()
        update_into(state, y, g, gains.control_period, c, diag)
        paper_step(0.0, y, x, p, u)
        assert np.array_equal(u, c) and np.array_equal(x[:8], used)
        assert np.array_equal(x[8:12], diag) and np.array_equal(x[12:], state)
