"""Sweeps over controllers (issue 25, parts 1 and 7): ``timo_controller.controller`` and a
plug-in's parameters as sweep keys, the Python loop for a plug-in without a compiled form, and a
plug-in's fault as a ``failed`` row with its reason.

Oracles: each row's metrics equal those of the same scenario built by the scenario loader
(``load_scenario`` with ``--set`` overrides) and run on its own by the loop the row names
(``closed_loop.run_scenario`` or ``batch_loop.run_compiled``); a fault's reason names the
controller, the stamp the plug-in was written to fail at and what it did; a LocalCluster sweep
gives the serial sweep's rows.
"""
from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from timo_analysis.report import metrics_from_arrays
from timo_offline.batch_loop import run_compiled
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import load_scenario
from timo_offline.sweep import RUN_ENVIRONMENT, SweepError, load_sweep, run_sweep

#: A hub PD in plain Python (no compiled form), one that raises from t = 0.1 s and one that
#: answers NaN from t = 0.1 s.
PLUGINS = '''
import math


class Hub:
    parameters = {'kp': {'default': 8.0, 'low': 0.0, 'high': 50.0,
                         'description': 'hub stiffness'},
                  'kd': 6.0}

    def __init__(self, params, period):
        self.kp, self.kd = params['kp'], params['kd']

    def step(self, t, y):
        return 0.0, -self.kp * (y[0] - math.pi / 3) - self.kd * y[1], 0.0


class Boom(Hub):
    def step(self, t, y):
        if t >= 0.1:
            raise RuntimeError('the law broke')
        return super().step(t, y)


class NotFinite(Hub):
    def step(self, t, y):
        return (math.nan, 0.0, 0.0) if t >= 0.1 else super().step(t, y)
'''

DURATION = 'timo_plant.duration=0.2'


@pytest.fixture
def plugin(tmp_path: Path) -> str:
    path = tmp_path / 'user' / 'mine.py'
    path.parent.mkdir()
    path.write_text(textwrap.dedent(PLUGINS))
    return str(path)


def _sweep(tmp_path: Path, text: str) -> Path:
    path = tmp_path / 'controllers.sweep.yaml'
    path.write_text(textwrap.dedent(text))
    return path


def _alone(*overrides: str) -> dict:
    """The metrics of one scenario run on its own: the compiled loop where the controller
    has a compiled form, else the Python loop (both the same bits where both run)."""
    scenario = load_scenario(None, (DURATION, *overrides))
    try:
        record = run_compiled(scenario)
    except ValueError:                                  # PluginError: no compiled form
        record = run_scenario(scenario)
    return metrics_from_arrays(record, theta_desired=scenario.gains.theta_desired)


def test_a_grid_over_controllers_and_a_plugin_parameter(tmp_path: Path, plugin: str) -> None:
    """A 4 × 2 grid of controllers (a built-in with a compiled form, a Python-only plug-in,
    one that raises, one that answers NaN) × the plug-in parameter kp they all declare: the
    compiled controller's rows ran the compiled loop, the Python plug-in's the Python loop,
    each with the metrics of its point run alone; the faulty ones are ``failed`` rows whose
    reason names the controller, t = 0.1 s and what it did; the sweep finishes."""
    specs = ['pd', f'{plugin}:Hub', f'{plugin}:Boom', f'{plugin}:NotFinite']
    spec = load_sweep(_sweep(tmp_path, f'''
        base:
          scenario: paper
          set: [{DURATION}]
        grid:
          timo_controller.controller: [{", ".join(specs)}]
          timo_controller.kp: [4.0, 20.0]
        stability: true
        '''))
    rows = run_sweep(spec, tmp_path / 'out', serial=True, quiet=True).rows
    assert [(r['timo_controller.controller'], r['timo_controller.kp']) for r in rows] == [
        (s, kp) for s in specs for kp in (4.0, 20.0)]
    assert [r['status'] for r in rows] == ['ok'] * 4 + ['failed'] * 4
    assert [r['loop'] for r in rows] == ['compiled'] * 2 + ['python'] * 6
    for row in rows[:4]:
        want = _alone(f'timo_controller.controller={row["timo_controller.controller"]}',
                      f'timo_controller.kp={row["timo_controller.kp"]}')
        assert row['tip_deflection_rms_late'] == want['tip_deflection_rms_late']
        assert row['e_final_abs'] == want['e_final_abs']
        # the paper's stability conditions say nothing of another controller
        assert not any(key.startswith('holds_') for key in row)
    assert rows[0]['e_final_abs'] != rows[1]['e_final_abs']         # kp reached the law
    for row in rows[4:6]:
        assert row['reason'].startswith(f"controller '{plugin}:Boom' failed at t = 0.100000")
        assert 'RuntimeError: the law broke' in row['reason']
        assert row['tip_deflection_rms_late'] is None and row['converged'] is False
    for row in rows[6:]:
        assert f"'{plugin}:NotFinite' failed at t = 0.100000" in row['reason']
        assert 'not finite' in row['reason'] and 'nan' in row['reason']


def test_the_paper_beside_a_plugin_keeps_its_stability_columns(tmp_path: Path,
                                                               plugin: str) -> None:
    """A grid of the paper's controller and a plug-in: the paper's row has the verdicts of
    conditions (44)-(53), computed as for a sweep of the paper alone; the plug-in's has none;
    a controller fixed in ``base.set`` makes its parameters sweepable keys."""
    spec = load_sweep(_sweep(tmp_path, f'''
        base: {{set: [{DURATION}]}}
        grid:
          timo_controller.controller: [paper, {plugin}:Hub]
        stability: true
        '''))
    paper, hub = run_sweep(spec, tmp_path / 'out', serial=True, quiet=True).rows
    alone = run_sweep(load_sweep(_sweep(tmp_path, f'base: {{set: [{DURATION}]}}')),
                      tmp_path / 'alone', serial=True, quiet=True).rows[0]
    assert paper['loop'] == 'compiled' and hub['loop'] == 'python'
    holds = [key for key in alone if key.startswith('holds_')]
    assert holds and all(paper[key] == alone[key] for key in holds)
    assert paper['tip_deflection_rms_late'] == alone['tip_deflection_rms_late']
    assert not any(key.startswith('holds_') for key in hub) and hub['stability_s'] == 0.0
    fixed = load_sweep(_sweep(tmp_path, f'''
        base: {{set: [{DURATION}, 'timo_controller.controller={plugin}:Hub']}}
        random: {{timo_controller.kd: {{relative: 0.5}}}}
        samples: 3
        '''))
    values = [row['timo_controller.kd'] for row in run_sweep(
        fixed, tmp_path / 'fixed', serial=True, quiet=True).rows]
    assert len(set(values)) == 3 and all(3.0 <= v <= 9.0 for v in values)   # 6 × (1 ± 0.5)


@pytest.mark.parametrize('grid, message', [
    ('timo_controller.controller: [pd]\n  timo_controller.kpp: [1.0]',
     "grid.timo_controller.kpp: unknown timo_controller parameter 'kpp' for controller 'pd' "
     "(did you mean 'kp'?"),
    ('timo_controller.controller: [pd, lqg]\n  timo_controller.kp: [1.0]',
     "grid.timo_controller.kp: 'kp' is a parameter of controller 'pd' but not of 'lqg': a "
     'swept key must be a parameter of every controller of the sweep'),
    ('timo_controller.kp: [1.0]', "grid.timo_controller.kp: unknown timo_controller "
     "parameter 'kp' (known: "),
    ('timo_controller.controller: [pd, pdd]',
     "grid.timo_controller.controller[1]: controller 'pdd': no controller named 'pdd' in the "
     "entry-point group 'timo.controllers' (did you mean 'pd'?)"),
    ('timo_controller.controller: [pd, pd]',
     "grid.timo_controller.controller: ['pd'] appear more than once"),
    ('timo_controller.controller: [3.0]',
     'grid.timo_controller.controller[0] = 3.0 must be a controller spec'),
    # the narrowest bounds of the controllers: the user's kp <= 50, pd's unbounded above
    ('timo_controller.controller: [pd, PLUGIN:Hub]\n  timo_controller.kp: [10.0, 60.0]',
     'grid.timo_controller.kp[1]: timo_controller.kp = 60.0: Invalid parameter value (60.0) '
     'for parameter. Reason: Parameter kp out of range Min: 0.0, Max: 50.0'),
])
def test_controller_keys_are_checked_before_anything_runs(tmp_path: Path, plugin: str,
                                                          grid: str, message: str) -> None:
    """A key no controller of the sweep declares (with a did-you-mean), one only some
    declare, a spec that does not load, a value out of a plug-in's bounds: a SweepError from
    load_sweep naming the key and what is allowed."""
    text = f'base: {{set: [{DURATION}]}}\ngrid:\n  {grid.replace("PLUGIN", plugin)}\n'
    with pytest.raises(SweepError) as error:
        load_sweep(_sweep(tmp_path, text))
    assert message in str(error.value)


@pytest.mark.parametrize('random, message', [
    ('timo_controller.controller: {uniform: [0.0, 1.0]}',
     'a random draw gives floats, timo_controller.controller is a STRING parameter (vary it '
     'on a grid)'),
    ('timo_controller.kp: {uniform: [10.0, 60.0]}',
     'random.timo_controller.kp = U(10, 60): its support [10, 60] is not in the range of '
     'timo_controller.kp, [0, 50]'),
    ('timo_controller.kp: {relative: 0.5}',
     'random.timo_controller.kp: a relative draw needs one base value, the controllers of the '
     'sweep have [8.0, '),
])
def test_controller_draws_are_checked_before_anything_runs(tmp_path: Path, plugin: str,
                                                           random: str, message: str) -> None:
    text = (f'base: {{set: [{DURATION}]}}\ngrid:\n  timo_controller.controller: '
            f'[pd, {plugin}:Hub]\nrandom:\n  {random}\nsamples: 2\n')
    if 'timo_controller.controller:' in random:
        text = f'base: {{set: [{DURATION}]}}\nrandom:\n  {random}\nsamples: 2\n'
    with pytest.raises(SweepError) as error:
        load_sweep(_sweep(tmp_path, text))
    assert message in str(error.value)


def test_a_local_cluster_gives_the_serial_rows_of_plugins(tmp_path: Path, plugin: str
                                                          ) -> None:
    """On a real LocalCluster (2 worker processes, each loading the user's file by its path)
    the Python plug-in's rows and a faulty plug-in's ``failed`` row are those of the serial
    sweep."""
    spec = load_sweep(_sweep(tmp_path, f'''
        base: {{set: [{DURATION}]}}
        grid:
          timo_controller.controller: [pd_boundary, {plugin}:Hub, {plugin}:Boom]
          timo_controller.kp: [4.0, 20.0]
        stability: false
        '''))
    serial = run_sweep(spec, tmp_path / 'serial', serial=True, quiet=True)
    cluster = run_sweep(spec, tmp_path / 'cluster', workers=2, quiet=True, batch_size=2)
    assert cluster.where == 'LocalCluster(2)' and cluster.ran == 6

    def comparable(rows: list[dict]) -> list[dict]:
        return [{k: v for k, v in row.items() if k not in RUN_ENVIRONMENT} for row in rows]

    assert comparable(cluster.rows) == comparable(serial.rows)
    assert [r['status'] for r in cluster.rows] == ['ok'] * 4 + ['failed'] * 2
    assert {r['worker'] for r in cluster.rows}.isdisjoint({r['worker'] for r in serial.rows})
