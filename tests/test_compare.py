"""``timo compare`` (timo_offline.compare): controllers side by side on one scenario and over
one sweep.

Oracles: each controller's metrics against the same scenario run on its own, outside the
comparison (the paper's through the Python reference loop ``run_scenario``, a baseline through
the compiled loop), so the comparison ran every controller on the same plant, disturbance
and seed and changed nothing else; the table's bold cell against the minimum of the JSON
values; a sweep comparison's rows against separate runs of the same points, and its draws
against each other (the same for every controller).  Runs are short (1-2 s simulated) where
the property does not need the paper's 19 s.
"""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from timo_analysis.report import metrics_from_arrays
from timo_offline.batch_loop import run_compiled
from timo_offline.closed_loop import run_scenario
from timo_offline.compare import best_of_row, parse_controllers, scenario_for
from timo_offline.scenario import load_scenario

USER_PLUGIN = '''
class MyPD:
    """A hub PD in plain Python (no compiled form: it runs in the Python loop)."""
    parameters = {'kp': 100.0, 'kd': 40.0}

    def __init__(self, params, period):
        self.kp, self.kd = params['kp'], params['kd']

    def step(self, t, measurement):
        e = measurement[0] - 1.0471975511965976
        return 0.0, -self.kp * e - self.kd * measurement[1], 0.0


class Breaks(MyPD):
    """Raises half-way through a run."""

    def step(self, t, measurement):
        if t >= 0.25:
            raise RuntimeError('the law broke')
        return super().step(t, measurement)
'''


def _timo(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'timo_cli.cli', *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope='module')
def plugin_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('user') / 'my_controllers.py'
    path.write_text(textwrap.dedent(USER_PLUGIN))
    return path


#: A scenario other than the paper's, with sensor noise of a given seed: each controller's
#: run alone of it must give the comparison's numbers.
SCENARIO = ('timo_plant.duration=2.0', 'timo_plant.disturbance_scale=0.5',
            'timo_plant.noise_hub_angle=1e-4', 'timo_plant.noise_tip_deflection_rate=1e-3',
            'timo_plant.noise_seed=11')


@pytest.fixture(scope='module')
def three(tmp_path_factory, plugin_file) -> tuple[subprocess.CompletedProcess, Path, dict]:
    out = tmp_path_factory.mktemp('compare')
    specs = f'paper,pd_boundary,{plugin_file}:MyPD'
    done = _timo('compare', '--controllers', specs, *(a for o in SCENARIO for a in ('--set', o)),
                 '--out', str(out))
    document = json.loads((out / 'comparison.json').read_text()) if done.returncode == 0 else {}
    return done, out, document


def test_compare_three_controllers_runs_each_on_the_same_scenario(three, plugin_file):
    """Three controllers (the paper's, a baseline, a user's plug-in from a file outside the
    repo, without a compiled form): one run each, whose metrics are those of the same
    scenario run on its own with that controller; the JSON holds the scenario and versions."""
    done, out, document = three
    assert done.returncode == 0, done.stderr
    base = load_scenario(None, SCENARIO)
    user = f'{plugin_file}:MyPD'
    assert list(document['controllers']) == ['paper', 'pd_boundary', user]
    assert document['scenario'] == base.to_yaml_dict()
    assert document['versions']['controllers']['pd_boundary'] == (
        'timo_controller_node.core.baselines:PDBoundary')
    assert {'numpy', 'numba', 'python', 'git_commit'} <= set(document['versions'])
    runs = {'paper': run_scenario(base),
            'pd_boundary': run_compiled(scenario_for(base, 'pd_boundary')),
            user: run_scenario(dataclasses.replace(base, controller=user))}
    for name, record in runs.items():
        got = document['controllers'][name]
        assert got['status'] == 'ok', got['reason']
        want = metrics_from_arrays(record, theta_desired=base.gains.theta_desired)
        for metric in ('tip_deflection_rms_late', 'e_final_abs', 'u_rms_late',
                       'gamma1_peak_abs', 'energy_final'):
            assert got[metric] == want[metric], (name, metric)
    assert document['controllers'][user]['loop'] == 'python'
    assert document['controllers']['pd_boundary']['loop'] == 'compiled'
    # the oracle can tell: another noise seed gives other numbers
    other = run_compiled(scenario_for(load_scenario(None, (*SCENARIO[:-1], 'timo_plant.'
                                                          'noise_seed=12')), 'pd_boundary'))
    assert metrics_from_arrays(other)['tip_deflection_rms_late'] != document['controllers'][
        'pd_boundary']['tip_deflection_rms_late']


def test_compare_table_marks_the_best_of_each_row_and_draws_the_overlays(three):
    done, out, document = three
    assert done.returncode == 0, done.stderr
    names = list(document['controllers'])
    table = (out / 'comparison.md').read_text()
    for metric in ('tip_deflection_rms_late', 'e_final_abs', 'u_peak_abs'):
        values = [document['controllers'][n][metric] for n in names]
        line = next(x for x in table.splitlines() if x.startswith(f'| {metric} |'))
        cells = [c.strip() for c in line.strip('|').split('|')][2:]
        best = int(np.argmin(values))
        assert cells[best].startswith('**') and sum(c.startswith('**') for c in cells) == len(
            best_of_row(values))
    for figure in ('tip_deflection', 'hub_angle_error', 'inputs', 'energy'):
        path = out / f'{figure}.png'
        assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
        assert f'({figure}.png)' in table


def test_a_failing_plugin_is_a_failed_row_and_exit_1(tmp_path, plugin_file):
    """A plug-in that raises mid-run: its column says failed and why, the others ran, the
    figures hold the rows before the fault, exit status 1 with the reason on stderr."""
    spec = f'{plugin_file}:Breaks'
    done = _timo('compare', '--controllers', f'pd,{spec}', '--set', 'timo_plant.duration=1.0',
                 '--out', str(tmp_path))
    assert done.returncode == 1, done.stderr
    document = json.loads((tmp_path / 'comparison.json').read_text())
    assert document['controllers']['pd']['status'] == 'ok'
    failed = document['controllers'][spec]
    assert failed['status'] == 'failed' and 'the law broke' in failed['reason']
    assert failed['tip_deflection_rms_late'] is None
    assert 'FAILED' in done.stderr and 'the law broke' in done.stderr
    assert (tmp_path / 'tip_deflection.png').exists()


@pytest.mark.parametrize('args, message', [
    (['--controllers', 'paper,,lqg'], 'none empty'),
    (['--controllers', 'paper,paper'], "['paper'] named more than once"),
    (['--controllers', 'paper,no_such_controller'], 'no_such_controller'),
    (['--controllers', 'paper', '--workers', '2'], 'go with --sweep'),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    done = _timo('compare', *args, '--out', str(tmp_path / 'out'), timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('timo compare: ') and message in lines[0]
    assert not (tmp_path / 'out' / 'comparison.json').exists()


def test_a_sweep_runs_a_controller_without_compiled_form_in_the_python_loop(tmp_path,
                                                                            plugin_file):
    """A Python-only plug-in in a sweep runs through the Python loop (the sweep engine's
    fallback): its rows say loop 'python', and their metrics are those of the same point run
    on its own with closed_loop.run_scenario."""
    from timo_offline.closed_loop import run_scenario

    spec_path = tmp_path / 'sweep.yaml'
    spec_path.write_text(SWEEP.replace('duration=1.0', 'duration=0.2'))
    out = tmp_path / 'out'
    spec = f'{plugin_file}:MyPD'
    done = _timo('compare', '--controllers', f'paper,{spec}', '--sweep', str(spec_path),
                 '--serial', '--quiet', '--no-plots', '--out', str(out), timeout=300)
    assert done.returncode == 0, done.stderr
    document = json.loads((out / 'comparison.json').read_text())
    assert document['controllers'][spec]['ok'] == 4
    folder = next(p for p in out.iterdir() if p.is_dir() and (p / 'rows.jsonl').exists()
                  and 'MyPD' in p.name)
    rows = [json.loads(x) for x in (folder / 'rows.jsonl').read_text().splitlines()]
    assert {r['loop'] for r in rows} == {'python'}
    base = load_scenario(None, ('timo_plant.duration=0.2',))
    row = min(rows, key=lambda r: r['index'])
    scenario = scenario_for(dataclasses.replace(
        base, plant=base.plant.replace(tip_mass=row['timo_plant.tip_mass'],
                                       hub_inertia=row['timo_plant.hub_inertia'])), spec)
    want = metrics_from_arrays(run_scenario(scenario), theta_desired=base.gains.theta_desired)
    assert row['tip_deflection_rms_late'] == want['tip_deflection_rms_late']


def test_parse_controllers():
    assert parse_controllers(' paper , lqg,a/b.py:C ') == ('paper', 'lqg', 'a/b.py:C')


SWEEP = """
base:
  scenario: paper
  set: [timo_plant.duration=1.0]
grid:
  timo_plant.tip_mass: [1.0, 3.0]
random:
  timo_plant.hub_inertia: {uniform: [0.8, 1.2]}
samples: 2
seed: 7
stability: true
converged: {e_final_abs: 0.05, tip_deflection_rms_late: 0.5}
"""


def test_compare_sweep_on_a_local_cluster(tmp_path):
    """The same 2 × 2 sweep for two controllers on one real LocalCluster (2 workers): each
    controller's rows are the same points (the same grid values and draws), each row's
    metrics those of the point run on its own, the summary's counts and success rate those
    of the rows, and the robustness figures are drawn per swept key."""
    spec_path = tmp_path / 'sweep.yaml'
    spec_path.write_text(SWEEP)
    out = tmp_path / 'out'
    done = _timo('compare', '--controllers', 'paper,pd_boundary', '--sweep', str(spec_path),
                 '--workers', '2', '--quiet', '--out', str(out))
    assert done.returncode == 0, done.stderr
    document = json.loads((out / 'comparison.json').read_text())
    assert document['sweep']['where'] == 'LocalCluster(2)'
    keys = ['timo_plant.tip_mass', 'timo_plant.hub_inertia']
    rows = {}
    for name in ('paper', 'pd_boundary'):
        lines = (out / name / 'rows.jsonl').read_text().splitlines()
        rows[name] = sorted((json.loads(x) for x in lines), key=lambda r: r['index'])
        assert len(rows[name]) == 4
    assert [[r[k] for k in keys] for r in rows['paper']] == [
        [r[k] for k in keys] for r in rows['pd_boundary']]
    assert len({r['timo_plant.hub_inertia'] for r in rows['paper']}) == 2   # drawn, seeded
    base = load_scenario(None, ('timo_plant.duration=1.0',))
    for name in ('paper', 'pd_boundary'):
        for row in rows[name]:
            scenario = scenario_for(dataclasses.replace(
                base, plant=base.plant.replace(tip_mass=row['timo_plant.tip_mass'],
                                               hub_inertia=row['timo_plant.hub_inertia'])),
                name)
            want = metrics_from_arrays(run_compiled(scenario),
                                       theta_desired=base.gains.theta_desired)
            assert row['status'] == 'ok'
            assert row['tip_deflection_rms_late'] == want['tip_deflection_rms_late']
            assert row['e_final_abs'] == want['e_final_abs']
        summary = document['controllers'][name]
        converged = sum(bool(r['converged']) for r in rows[name])
        assert summary['runs'] == 4 and summary['ok'] == 4
        assert summary['success_rate'] == converged / 4
        values = sorted(r['tip_deflection_rms_late'] for r in rows[name])
        assert summary['tip_deflection_rms_late_max'] == values[-1]
        assert summary['worst']['tip_deflection_rms_late'] == values[-1]
        assert summary['tip_deflection_rms_late_p50'] == pytest.approx(np.median(values))
        assert (out / name / 'summary.md').exists()
    # the paper's stability conditions only for the paper's controller
    assert any(k.startswith('holds_') for k in rows['paper'][0])
    assert not any(k.startswith('holds_') for k in rows['pd_boundary'][0])
    for key in keys:
        assert (out / f'robustness_{key}.png').read_bytes()[:4] == b'\x89PNG'
    table = (out / 'comparison.md').read_text()
    assert '| success rate |' in table and 'Worst case' in table
