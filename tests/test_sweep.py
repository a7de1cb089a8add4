"""``timo sweep`` (timo_offline.sweep): grid and Monte Carlo rows, resume, failures, Dask.

Oracles: separate ``timo sim --loop python`` runs of the same scenarios (the reference loop,
through the command a user would run) for the grid rows' metrics; a second identical sweep for
reproducibility; the first sweep's table for a resumed one; a LocalCluster sweep for the same
sweep on a separately started ``dask scheduler`` + two ``dask worker`` processes.  Runs are
short (0.5-1 s of simulated time) where the property does not need the paper's 19 s.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from timo_analysis.report import metrics_from_arrays
from timo_offline.scenario import load_scenario
from timo_offline.sweep import (
    ROWS_FILE,
    SweepError,
    load_sweep,
    points,
    run_id,
    run_sweep,
)
from timo_offline.sweep_report import write_outputs

REPO = Path(__file__).resolve().parents[1]
#: Columns that say where and how fast a row ran, not what it computed.
RUN_ENVIRONMENT = ('wall_time_s', 'worker')


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in RUN_ENVIRONMENT} for row in rows]


GRID_2X3 = """
base:
  scenario: paper
  set: [timo_plant.duration=1.0]
grid:
  timo_controller.k3: [100.0, 400.0]
  timo_controller.k5: [0.5, 1.0, 10.0]
stability: false
"""

MONTE_CARLO = """
base:
  set: [timo_plant.duration=0.5]
random:
  timo_plant.tip_mass: {relative: 0.5}
  timo_plant.hub_inertia: {uniform: [0.5, 1.5]}
  timo_controller.k1: {normal: [50.0, 5.0]}
samples: 8
seed: 42
stability: false
"""


def test_grid_rows_equal_separate_timo_sim_runs(tmp_path: Path) -> None:
    """A 2 × 3 grid gives 6 rows, in grid order (last key fastest), whose metrics equal those
    of 6 separate ``timo sim --loop python`` runs of the same values."""
    spec = load_sweep(_write(tmp_path / 'grid.yaml', GRID_2X3))
    result = run_sweep(spec, tmp_path / 'out', serial=True, quiet=True)
    rows = result.rows
    expected = [(k3, k5) for k3 in (100.0, 400.0) for k5 in (0.5, 1.0, 10.0)]
    assert [(r['timo_controller.k3'], r['timo_controller.k5']) for r in rows] == expected
    assert [r['index'] for r in rows] == list(range(6))
    for row, (k3, k5) in zip(rows, expected, strict=True):
        out = tmp_path / f'sim_{k3}_{k5}.npz'
        subprocess.run(
            [sys.executable, '-m', 'timo_cli.cli', 'sim', '--loop', 'python', '--quiet',
             '--set', 'timo_plant.duration=1.0', '--set', f'timo_controller.k3={k3}',
             '--set', f'timo_controller.k5={k5}', '--out', str(out)],
            check=True, capture_output=True, timeout=120)
        with np.load(out) as record:
            metrics = metrics_from_arrays(dict(record), theta_desired=np.pi / 3)
        assert row['status'] == 'ok'
        for name, value in metrics.items():
            assert row[name] == value, (k3, k5, name)
    # the run ids are the hashes of the full scenarios
    scenario = load_scenario(overrides=('timo_plant.duration=1.0', 'timo_controller.k3=400.0',
                                        'timo_controller.k5=10.0'))
    assert rows[-1]['run_id'] == run_id(scenario, False)
    assert len({r['run_id'] for r in rows}) == 6


def test_seeded_monte_carlo_is_reproducible_row_for_row(tmp_path: Path) -> None:
    """The same sweep file twice gives the same rows (values, metrics, ids); the draws lie in
    their ranges; another seed gives other draws."""
    path = _write(tmp_path / 'mc.yaml', MONTE_CARLO)
    first = run_sweep(load_sweep(path), tmp_path / 'a', serial=True, quiet=True).rows
    second = run_sweep(load_sweep(path), tmp_path / 'b', serial=True, quiet=True).rows
    assert len(first) == 8
    assert _comparable(first) == _comparable(second)
    masses = np.array([r['timo_plant.tip_mass'] for r in first])
    assert np.all((masses >= 1.0) & (masses <= 3.0)) and np.ptp(masses) > 0.1
    hubs = np.array([r['timo_plant.hub_inertia'] for r in first])
    assert np.all((hubs >= 0.5) & (hubs <= 1.5))
    other = load_sweep(_write(tmp_path / 'mc2.yaml', MONTE_CARLO.replace('42', '43')))
    assert [p.params for p in points(other)] != [p.params for p in points(load_sweep(path))]


def test_resume_skips_done_rows(tmp_path: Path) -> None:
    """A sweep stopped after 3 of 8 rows (rows.jsonl cut, its last line half written) runs
    only the 5 missing rows when started again, keeps the 3 as they were, and ends with the
    table of an uninterrupted sweep."""
    path = _write(tmp_path / 'mc.yaml', MONTE_CARLO)
    full = run_sweep(load_sweep(path), tmp_path / 'full', serial=True, quiet=True).rows
    out = tmp_path / 'resumed'
    out.mkdir()
    lines = (tmp_path / 'full' / ROWS_FILE).read_text().splitlines()
    (out / ROWS_FILE).write_text('\n'.join(lines[:3]) + '\n' + lines[3][:40])
    result = run_sweep(load_sweep(path), out, serial=True, quiet=True)
    assert (result.ran, result.skipped) == (5, 3)
    assert _comparable(result.rows) == _comparable(full)
    kept = [json.loads(line) for line in lines[:3]]
    by_id = {r['run_id']: r for r in result.rows}
    for row in kept:                         # not recomputed: even the wall time is the same
        assert by_id[row['run_id']]['wall_time_s'] == row['wall_time_s']
    again = run_sweep(load_sweep(path), out, serial=True, quiet=True)
    assert (again.ran, again.skipped) == (0, 8)


def test_diverging_and_invalid_draws_are_rows_with_their_reason(tmp_path: Path) -> None:
    """tip_mass = 0 diverges and tip_mass = -1 is not a valid plant: both are rows (diverged,
    invalid) with a reason naming the parameter, beside a normal row; the sweep finishes."""
    spec = load_sweep(_write(tmp_path / 'bad.yaml', """
base: {set: [timo_plant.duration=0.5]}
grid:
  timo_plant.tip_mass: [0.0, -1.0, 2.0]
stability: true
"""))
    rows = run_sweep(spec, tmp_path / 'out', serial=True, quiet=True).rows
    diverged, invalid, ok = rows
    assert diverged['status'] == 'diverged' and diverged['diverged'] is True
    assert 'tip_mass=0.0' in diverged['reason'] and 0 < diverged['diverged_at'] < 0.1
    assert diverged['tip_deflection_rms_late'] is None
    # the stability core takes M > 0 only (the plant takes M >= 0): a column says so
    assert 'tip_mass = 0.0' in diverged['stability_error']
    assert ok['conditions_all_hold'] is False and ok['linearised_stable'] is True
    assert invalid['status'] == 'invalid' and 'tip_mass out of range Min: 0.0' in invalid['reason']
    assert ok['status'] == 'ok' and ok['tip_deflection_rms_late'] > 0
    written = write_outputs(spec, run_sweep(spec, tmp_path / 'out', serial=True,
                                            quiet=True), tmp_path / 'out')
    table = pq.read_table(written['parquet']).to_pylist()
    assert [r['status'] for r in table] == ['diverged', 'invalid', 'ok']
    assert 'lines.png' in {p.name for p in written['figures']}
    assert 'diverged' in written['summary'].read_text()


def test_outputs_of_a_2d_grid_and_a_monte_carlo(tmp_path: Path) -> None:
    """A 2-D grid writes heatmaps and the conditions-vs-converged map; a Monte Carlo writes
    the histograms/ECDF; Parquet and CSV hold one row per run."""
    spec = load_sweep(_write(tmp_path / 'grid.yaml', GRID_2X3.replace(
        'stability: false', 'stability: true').replace('duration=1.0', 'duration=0.2')))
    result = run_sweep(spec, tmp_path / 'g', serial=True, quiet=True)
    written = write_outputs(spec, result, tmp_path / 'g')
    names = {p.name for p in written['figures']}
    assert {'heatmap_tip_deflection_rms_late.png', 'conditions_vs_converged.png'} <= names
    assert pq.read_table(written['parquet']).num_rows == 6
    assert len((tmp_path / 'g' / 'results.csv').read_text().splitlines()) == 7
    row = result.rows[0]
    assert row['holds_44_k5_EI_2'] is False and row['holds_44_k1_K_2'] is True   # k5 < EI/2
    mc = load_sweep(_write(tmp_path / 'mc.yaml', MONTE_CARLO))
    written = write_outputs(mc, run_sweep(mc, tmp_path / 'm', serial=True, quiet=True),
                            tmp_path / 'm')
    assert 'distributions.png' in {p.name for p in written['figures']}


@pytest.mark.parametrize('text, message', [
    ('grid: {timo_controller.k3: 5.0}', 'grid.timo_controller.k3 = 5.0 must be a non-empty'),
    ('grid: {k3: [1.0]}', "key 'k3' must look like timo_plant.<name>"),
    ('random: {timo_plant.tip_mass: {relative: 1.5}}\nsamples: 2', 'must be in (0, 1)'),
    ('random: {timo_plant.tip_mass: {uniform: [2.0, 1.0]}}\nsamples: 2', 'needs low < high'),
    ('random: {timo_plant.tip_mass: {uniform: [1.0, 2.0]}}', 'samples = None'),
    ('grid: {timo_controller.k3: [1.0]}\nsamples: 3', 'needs random draws'),
    ('sample: 3', "unknown keys ['sample']"),
    ('base: {set: [timo_plant.tip_mas=1.0]}',
     "unknown timo_plant parameter 'tip_mas' (did you mean 'tip_mass'?"),
    ('random: {timo_controller.k_hat0: {relative: 0.5}}\nsamples: 2', 'zero base value'),
])
def test_bad_sweep_files_are_named(tmp_path: Path, text: str, message: str) -> None:
    """A bad sweep file is a SweepError naming the key and what is allowed."""
    with pytest.raises(SweepError) as error:
        load_sweep(_write(tmp_path / 'bad.yaml', text))
    assert message in str(error.value)


def test_timo_sweep_cli_bad_input_is_one_line(tmp_path: Path) -> None:
    """timo sweep with a bad file: exit status 2, one line, no traceback."""
    done = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'sweep', str(_write(tmp_path / 'bad.yaml',
                                                                    'grid: 3')),
         '--out', str(tmp_path / 'out')], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and 'Traceback' not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and 'grid = 3' in done.stderr


def _start(command: list[str], log: Path) -> subprocess.Popen:
    handle = open(log, 'w')  # noqa: SIM115 - lives as long as the process
    return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT,
                            start_new_session=True)


@pytest.mark.slow
def test_local_cluster_and_a_separate_dask_cluster_give_the_same_table(tmp_path: Path
                                                                       ) -> None:
    """The same sweep through ``timo sweep`` on its LocalCluster (2 workers) and on a cluster
    of a ``dask scheduler`` and two ``dask worker`` processes started here (``--scheduler``)
    gives the same table; the rows of the second ran on those two workers."""
    spec_path = _write(tmp_path / 'mc.yaml', MONTE_CARLO.replace('stability: false',
                                                                 'stability: true'))
    timo = [sys.executable, '-m', 'timo_cli.cli', 'sweep', str(spec_path), '--quiet']
    subprocess.run([*timo, '--out', str(tmp_path / 'local'), '--workers', '2'], check=True,
                   capture_output=True, timeout=300)
    scheduler_file = tmp_path / 'scheduler.json'
    dask = str(Path(sys.executable).with_name('dask'))
    processes = [_start([dask, 'scheduler', '--scheduler-file', str(scheduler_file),
                         '--host', '127.0.0.1', '--port', '0', '--no-dashboard'],
                        tmp_path / 'scheduler.log')]
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert scheduler_file.exists(), (tmp_path / 'scheduler.log').read_text()
        address = json.loads(scheduler_file.read_text())['address']
        for i in range(2):
            processes.append(_start([dask, 'worker', address, '--nthreads', '1',
                                     '--nworkers', '1', '--no-dashboard', '--name', f'w{i}'],
                                    tmp_path / f'worker{i}.log'))
        done = subprocess.run([*timo, '--out', str(tmp_path / 'remote'), '--scheduler',
                               address], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
    finally:
        for process in processes:
            process.terminate()
        for process in processes:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
    local = pq.read_table(tmp_path / 'local' / 'results.parquet').to_pylist()
    remote = pq.read_table(tmp_path / 'remote' / 'results.parquet').to_pylist()
    assert len(local) == 8 and _comparable(local) == _comparable(remote)
    worker_pids = {int(row['worker'].rsplit(':', 1)[1]) for row in remote}
    assert worker_pids and os.getpid() not in worker_pids
