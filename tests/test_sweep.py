"""``timo sweep`` (timo_offline.sweep): grid and Monte Carlo rows, resume, failures, Dask.

Oracles: separate ``timo sim --loop python`` runs of the same scenarios (the reference loop,
through the command a user would run) for the grid rows' metrics; a second identical sweep for
reproducibility; the first sweep's table for a resumed one; a LocalCluster sweep for the same
sweep on a separately started ``dask scheduler`` + two ``dask worker`` processes.  Runs are
short (0.5-1 s of simulated time) where the property does not need the paper's 19 s.
"""
from __future__ import annotations

import copy
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from timo_analysis.report import metrics_from_arrays
from timo_offline.scenario import (
    PAPER_SCENARIO,
    load_scenario,
    scenario_from_dict,
    set_value,
    varied_keys,
    with_values,
)
from timo_offline.sweep import (
    REFUSE_ABOVE_S,
    ROWS_FILE,
    RUN_ENVIRONMENT,
    Progress,
    SweepError,
    SweepTooLarge,
    _DrawStreams,
    check_size,
    default_workers,
    iter_points,
    load_sweep,
    points,
    run_id,
    run_sweep,
)
from timo_offline.sweep_report import write_outputs

REPO = Path(__file__).resolve().parents[1]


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


def test_diverging_and_invalid_points_are_rows_with_their_reason(tmp_path: Path) -> None:
    """tip_mass = 0 diverges; EI = 1000 N m² on N = 100 segments makes Δt = 0.5 ms exceed the
    grid's leapfrog bound, though each of those values alone is a valid scenario (so the file
    is accepted): only the run can tell.  Both are rows with a reason naming the parameter,
    beside normal rows; the sweep finishes."""
    spec = load_sweep(_write(tmp_path / 'bad.yaml', """
base: {set: [timo_plant.duration=0.5]}
grid:
  timo_plant.tip_mass: [0.0, 2.0]
  timo_plant.bending_stiffness: [10.0, 1000.0]
  timo_plant.segments: [20, 100]
stability: true
"""))
    rows = run_sweep(spec, tmp_path / 'out', serial=True, quiet=True).rows
    by = {(r['timo_plant.tip_mass'], r['timo_plant.bending_stiffness'],
           r['timo_plant.segments']): r for r in rows}
    diverged, ok = by[(0.0, 10.0, 20)], by[(2.0, 10.0, 20)]
    assert [r['status'] for r in rows] == ['diverged', 'diverged', 'diverged', 'invalid',
                                           'ok', 'ok', 'ok', 'invalid']
    assert diverged['diverged'] is True and 'tip_mass=0.0' in diverged['reason']
    assert 0 < diverged['diverged_at'] < 0.1 and diverged['tip_deflection_rms_late'] is None
    # the stability core takes M > 0 only (the plant takes M >= 0): a column says so
    assert 'tip_mass = 0.0' in diverged['stability_error']
    assert ok['conditions_all_hold'] is False and ok['linearised_stable'] is True
    invalid = by[(2.0, 1000.0, 100)]
    assert 'time_step = 0.0005 s is out of range' in invalid['reason']
    assert 'leapfrog stability bound' in invalid['reason']
    assert ok['status'] == 'ok' and ok['tip_deflection_rms_late'] > 0
    written = write_outputs(spec, run_sweep(spec, tmp_path / 'out', serial=True,
                                            quiet=True), tmp_path / 'out')
    table = pq.read_table(written['parquet']).to_pylist()
    assert [r['status'] for r in table] == [r['status'] for r in rows]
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
    line = load_sweep(_write(tmp_path / 'line.yaml', GRID_2X3.replace(
        'duration=1.0', 'duration=0.2').replace('  timo_controller.k5: [0.5, 1.0, 10.0]\n', '')))
    written = write_outputs(line, run_sweep(line, tmp_path / 'l', serial=True, quiet=True),
                            tmp_path / 'l')
    assert 'lines.png' in {p.name for p in written['figures']}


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
    # every key names a parameter a scenario holds
    ('grid: {timo_plant.tip_mas: [1.0]}',
     "grid.timo_plant.tip_mas: unknown timo_plant parameter 'tip_mas' (did you mean "
     "'tip_mass'?"),
    ('random: {timo_controller.k33: {uniform: [1.0, 2.0]}}\nsamples: 2',
     "random.timo_controller.k33: unknown timo_controller parameter 'k33' (did you mean 'k3'?"),
    ('grid: {timo_plant.busy_wait: [true, false]}',
     "'busy_wait' is a setting of the timo_plant node, not of the run"),
    # every grid value, alone on the base, is a valid scenario (the loader's rules)
    ('grid: {timo_plant.tip_mass: [2.0, -1.0]}',
     'grid.timo_plant.tip_mass[1]: timo_plant.tip_mass = -1.0: Invalid parameter value (-1.0) '
     'for parameter. Reason: Parameter tip_mass out of range Min: 0.0, Max: 1000000.0'),
    ('grid: {timo_controller.k3: [100]}', 'a double needs a decimal point: 100.0'),
    ('grid: {timo_plant.mass_per_length: [0.0]}',
     'mass_per_length = 0.0 is out of range: must be > 0'),
    ("grid: {timo_controller.k3: ['1e3']}", "Trying to set parameter 'k3' to '1e3' of type "
     "'STRING'"),
    # every random draw's support lies in the range, and its ends and middle are valid
    ('random: {timo_plant.tip_mass: {uniform: [-1.0, 1.0]}}\nsamples: 2',
     'its support [-1, 1] is not in the range of timo_plant.tip_mass, [0, 1e+06]'),
    ('random: {timo_plant.tip_mass: {normal: [2.0, 0.5]}}\nsamples: 2',
     'its support mean ± 6 std = [-1, 5] is not in the range of timo_plant.tip_mass, '
     '[0, 1e+06]; a normal draw cut to the range is written {normal: [mean, std, low, high]}'),
    ('random: {timo_plant.tip_mass: {normal: [2.0, 0.5, -1.0, 3.0]}}\nsamples: 2',
     'its support [-1, 3] is not in the range'),
    ('random: {timo_controller.k1: {uniform: [0.0, 10.0]}}\nsamples: 2',
     'the value 0 of its support: timo_controller.k1 = 0.0: k1 = 0.0 is out of range: must '
     'be > 0'),
    ('random: {timo_plant.time_step: {uniform: [1.0e-4, 5.0e-4]}}\nsamples: 2',
     'the value 0.0003 of its support: control_period = 0.0005 s is out of range: must be a '
     'whole multiple'),
    ('random: {timo_plant.segments: {uniform: [10.0, 20.0]}}\nsamples: 2',
     'a random draw gives floats, timo_plant.segments is a INTEGER parameter'),
    ('max_runs: 0', 'max_runs = 0 is out of range: must be an integer >= 1'),
])
def test_bad_sweep_files_are_named(tmp_path: Path, text: str, message: str) -> None:
    """A bad sweep file is a SweepError naming the key and what is allowed; the values and
    the draws are checked by the scenario loader's rules before any run."""
    with pytest.raises(SweepError) as error:
        load_sweep(_write(tmp_path / 'bad.yaml', text))
    assert message in str(error.value)


def test_draws_that_are_taken(tmp_path: Path) -> None:
    """A normal draw with mean ± 6 std in the range is taken; one cut to [low, high] gives
    values in [low, high] only, with the mean and spread of the truncated normal; values in a
    grid are typed as a params file types them (``1.5e3`` and ``1e3`` are doubles)."""
    spec = load_sweep(_write(tmp_path / 'ok.yaml', '''
grid: {timo_controller.k3: [1e3, 1.5e3]}
random:
  timo_plant.tip_mass: {normal: [2.0, 0.3]}
  timo_plant.hub_inertia: {normal: [1.0, 0.5, 0.8, 1.1]}
samples: 4000
seed: 3
'''))
    assert spec.grid == (('timo_controller.k3', (1000.0, 1500.0)),)
    draws = np.array([[p.params['timo_plant.tip_mass'], p.params['timo_plant.hub_inertia']]
                      for p in itertools.islice(iter_points(spec), 4000)])
    assert draws[:, 1].min() >= 0.8 and draws[:, 1].max() <= 1.1
    from scipy.stats import truncnorm
    cut = truncnorm((0.8 - 1.0) / 0.5, (1.1 - 1.0) / 0.5, loc=1.0, scale=0.5)
    assert abs(draws[:, 1].mean() - cut.mean()) < 4 * cut.std() / np.sqrt(4000)
    assert abs(draws[:, 0].std() - 0.3) < 0.02


def test_timo_sweep_cli_bad_input_is_one_line(tmp_path: Path) -> None:
    """timo sweep with a bad file: exit status 2, one line, no traceback."""
    done = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'sweep', str(_write(tmp_path / 'bad.yaml',
                                                                    'grid: 3')),
         '--out', str(tmp_path / 'out')], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and 'Traceback' not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and 'grid = 3' in done.stderr


def _rows_on_disk(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _wait_for_rows(path: Path, count: int, process: subprocess.Popen,
                   timeout: float = 180.0) -> list[dict]:
    """Wait until ``count`` rows are on disk (the sweep still running), return them."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            rows = _rows_on_disk(path)
            if len(rows) >= count:
                return rows
        assert process.poll() is None, process.communicate()
        time.sleep(0.02)
    raise AssertionError(f'fewer than {count} rows in {timeout} s')


SLOW_ENOUGH = """
base: {set: [timo_plant.duration=0.5]}
random:
  timo_plant.tip_mass: {relative: 0.5}
samples: 200
seed: 5
stability: false
"""


def test_ctrl_c_then_the_same_command_loses_no_row_and_duplicates_none(tmp_path: Path
                                                                       ) -> None:
    """``timo sweep`` stopped by SIGINT (Ctrl-C) once 3 rows are on disk exits 130 with what is
    done; the same command again runs only the rest: 200 rows, each run once, the first ones
    as they were."""
    path = _write(tmp_path / 'mc.yaml', SLOW_ENOUGH)
    out = tmp_path / 'out'
    command = [sys.executable, '-m', 'timo_cli.cli', 'sweep', str(path), '--out', str(out),
               '--serial', '--batch-size', '1', '--quiet', '--no-plots']
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    _wait_for_rows(out / ROWS_FILE, 3, process)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    before = _rows_on_disk(out / ROWS_FILE)
    assert 3 <= len(before) < 200 and 'run the same command again to resume' in stderr
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    after = _rows_on_disk(out / ROWS_FILE)
    assert len(after) == 200 and len({r['run_id'] for r in after}) == 200
    assert after[:len(before)] == before
    table = pq.read_table(out / 'results.parquet').to_pylist()
    assert [r['index'] for r in table] == list(range(200))


def test_a_killed_worker_loses_no_row_and_duplicates_none(tmp_path: Path) -> None:
    """SIGKILL to one of the two LocalCluster workers once 6 rows are on disk: Dask runs its
    batches again (the nanny starts a new worker), the sweep ends normally with every row
    once, and later rows ran on other processes."""
    path = _write(tmp_path / 'mc.yaml', SLOW_ENOUGH.replace('stability: false',
                                                            'stability: true'))
    out = tmp_path / 'out'
    process = subprocess.Popen([sys.executable, '-m', 'timo_cli.cli', 'sweep', str(path),
                                '--out', str(out), '--workers', '2', '--batch-size', '2',
                                '--quiet', '--no-plots'],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rows = _wait_for_rows(out / ROWS_FILE, 6, process)
    killed = int(rows[0]['worker'].rsplit(':', 1)[1])
    os.kill(killed, signal.SIGKILL)
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr
    after = _rows_on_disk(out / ROWS_FILE)
    assert len(after) == 200 and len({r['run_id'] for r in after}) == 200
    assert all(r['status'] == 'ok' for r in after)
    pids = [int(r['worker'].rsplit(':', 1)[1]) for r in after]
    assert killed in pids and pids[-1] != killed


def _start(command: list[str], log: Path) -> subprocess.Popen:
    handle = open(log, 'w')  # noqa: SIM115 - lives as long as the process
    return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT,
                            start_new_session=True)


@pytest.mark.slow
def test_local_cluster_and_a_separate_dask_cluster_give_the_same_table(tmp_path: Path
                                                                       ) -> None:
    """The same sweep on a LocalCluster (2 workers, what ``timo sweep`` starts) and through
    ``timo sweep --scheduler`` on a cluster of a ``dask scheduler`` and two ``dask worker``
    processes started here gives the same table; the rows of the second ran on those two
    workers.  (The separate cluster starts while the LocalCluster sweep runs.)"""
    spec_path = _write(tmp_path / 'mc.yaml', MONTE_CARLO.replace('stability: false',
                                                                 'stability: true'))
    scheduler_file = tmp_path / 'scheduler.json'
    dask = str(Path(sys.executable).with_name('dask'))
    processes = [_start([dask, 'scheduler', '--scheduler-file', str(scheduler_file),
                         '--host', '127.0.0.1', '--port', '0', '--no-dashboard'],
                        tmp_path / 'scheduler.log')]
    try:
        for i in range(2):
            processes.append(_start([dask, 'worker', '--scheduler-file', str(scheduler_file),
                                     '--nthreads', '1', '--nworkers', '1', '--no-dashboard',
                                     '--name', f'w{i}'], tmp_path / f'worker{i}.log'))
        spec = load_sweep(spec_path)
        local_result = run_sweep(spec, tmp_path / 'local', workers=2, quiet=True)
        assert local_result.where == 'LocalCluster(2)' and local_result.workers == 2
        write_outputs(spec, local_result, tmp_path / 'local')
        deadline = time.monotonic() + 120
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert scheduler_file.exists(), (tmp_path / 'scheduler.log').read_text()
        address = json.loads(scheduler_file.read_text())['address']
        done = subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'sweep', str(spec_path),
                               '--quiet', '--out', str(tmp_path / 'remote'), '--scheduler',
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
    local_pids = {int(row['worker'].rsplit(':', 1)[1]) for row in local}
    worker_pids = {int(row['worker'].rsplit(':', 1)[1]) for row in remote}
    assert worker_pids and os.getpid() not in worker_pids and not worker_pids & local_pids


# --- checked before anything runs, at any size -----------------------------------------------

_SIZE_VALUES = [1.0 + 0.01 * i for i in range(1000)]


def test_a_sweep_of_more_than_a_day_is_refused_up_front(tmp_path: Path) -> None:
    """A billion-run grid is checked and refused before any run, with its size and an
    estimate of its time; ``--yes`` or ``max_runs`` lets it through; points are made lazily
    (the first come at once), and a ``max_runs`` below the size is refused."""
    grid = '\n'.join(f'  timo_controller.{k}: {_SIZE_VALUES}' for k in ('k1', 'k3', 'k4'))
    path = _write(tmp_path / 'big.yaml', f'grid:\n{grid}\nstability: false\n')
    done = subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'sweep', str(path), '--out',
                           str(tmp_path / 'out')], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and 'Traceback' not in done.stderr
    assert 'the sweep has 1,000,000,000 runs (1000 timo_controller.k1 × 1000 ' \
           'timo_controller.k3 × 1000 timo_controller.k4), about ' in done.stderr
    assert f'days on {default_workers()} worker(s)' in done.stderr and '--yes' in done.stderr
    assert not (tmp_path / 'out' / ROWS_FILE).exists()          # nothing ran
    spec = load_sweep(path)
    assert spec.runs == 1000**3
    assert check_size(spec, 2, yes=True) > REFUSE_ABOVE_S
    first = list(itertools.islice(iter_points(spec), 3))
    assert [p.params['timo_controller.k4'] for p in first] == _SIZE_VALUES[:3]
    allowed = load_sweep(_write(tmp_path / 'allowed.yaml',
                                path.read_text() + f'max_runs: {1000**3}\n'))
    assert check_size(allowed, 2) > REFUSE_ABOVE_S
    small = load_sweep(_write(tmp_path / 'small.yaml', path.read_text() + 'max_runs: 1000\n'))
    with pytest.raises(SweepTooLarge, match='more than its max_runs = 1,000'):
        check_size(small, 2, yes=True)


def test_draws_come_in_chunks_with_the_values_of_one_call(tmp_path: Path) -> None:
    """The lazy draws (a chunk at a time, each key from its own generator state) are the values
    ``draw.sample(rng, samples)`` gives key after key from one generator: a seeded sweep's
    draws do not depend on the chunking."""
    spec = load_sweep(_write(tmp_path / 'draws.yaml', """
random:
  timo_plant.tip_mass: {relative: 0.5}
  timo_plant.hub_inertia: {normal: [1.0, 0.1]}
  timo_plant.tip_inertia: {normal: [0.1, 0.05, 0.01, 0.3]}
  timo_controller.k1: {uniform: [10.0, 100.0]}
samples: 20000
seed: 11
"""))
    assert spec.samples > 2 * _DrawStreams.CHUNK
    rng = np.random.default_rng(11)
    eager = np.column_stack([draw.sample(rng, spec.samples) for _, draw in spec.random])
    lazy = np.array(list(_DrawStreams(spec)))
    assert np.array_equal(lazy, eager)


_KEYS = st.sampled_from([(section, name) for section in ('timo_plant', 'timo_controller')
                         for name in varied_keys(section)])
_POINT_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False),
    st.sampled_from([0.0, 0.5, 2.0, 19.0, 1e-4, 2.5e-4, 5e-4, 1e6, -1.0, 1e300]),
    st.integers(-3, 300), st.booleans(), st.none(),
    st.sampled_from(['paper', 'rest', 'zero', 'x', 'at 0.2: tip_mass=3.0']),
    st.lists(st.floats(0.1, 3.0), min_size=2, max_size=2))


@settings(max_examples=150, deadline=None)
@given(changes=st.dictionaries(_KEYS, _POINT_VALUES, min_size=1, max_size=3))
def test_a_point_is_built_by_the_loaders_rules(changes) -> None:
    """A sweep point (``scenario.with_values``, no YAML) is the scenario the loader reads from
    the base document with the same values (equal scenarios and run ids), or both refuse it
    with the same reason."""
    document = yaml.safe_load(PAPER_SCENARIO.read_text())
    set_value(document, 'timo_plant', 'duration', 0.5)
    base = scenario_from_dict(copy.deepcopy(document))
    for (section, name), value in changes.items():
        set_value(document, section, name, value)
    try:
        reference = scenario_from_dict(document)
    except (ValueError, ArithmeticError) as error:  # a length of 1e-200 overflows the bound
        reference = error
    try:
        fast = with_values(base, changes, 'point')
    except (ValueError, ArithmeticError) as error:
        fast = error
    if isinstance(reference, Exception):
        assert type(fast) is type(reference), (changes, fast, reference)
        if None in changes.values():
            return              # YAML writes None as null, a string; both refuse it
        reason = getattr(reference, 'reason', str(reference))
        assert (getattr(fast, 'reason', None) == reason
                or str(reference).rsplit(': ', 1)[-1] in str(fast)), (fast, reference)
    else:
        assert not isinstance(fast, Exception), (changes, fast)
        assert fast == reference and run_id(fast, False) == run_id(reference, False)


def test_the_stability_search_runs_once_per_plant_and_gains(tmp_path: Path,
                                                            monkeypatch) -> None:
    """A grid over an initial estimate and the disturbance with stability on computes the
    stability report once (it depends on plant and gains only); one over k3 once per k3; the
    rows' verdicts are those of the cache-free computation."""
    from timo_offline import stability, sweep
    calls = []
    report = stability.stability_report

    def counted(scenario, *args):
        calls.append(scenario.gains.k3)
        return report(scenario, *args)

    monkeypatch.setattr(stability, 'stability_report', counted)
    sweep._STABILITY_CACHE.clear()
    spec = load_sweep(_write(tmp_path / 'est.yaml', """
base: {set: [timo_plant.duration=0.1]}
grid:
  timo_controller.m_hat0: [0.0, 1.0, 2.0]
  timo_plant.disturbance_scale: [0.0, 1.0]
"""))
    rows = run_sweep(spec, tmp_path / 'a', serial=True, quiet=True).rows
    assert len(rows) == 6 and len(calls) == 1
    stability_columns = [k for k in rows[0] if k.startswith(('holds_', 'conditions_',
                                                             'linearised_'))]
    assert all({k: r[k] for k in stability_columns} == {k: rows[0][k] for k in
                                                        stability_columns} for r in rows)
    sweep._STABILITY_CACHE.clear()
    direct = report(points(spec)[0].scenario)
    assert rows[0]['conditions_all_hold'] == direct['all_hold']
    calls.clear()
    spec = load_sweep(_write(tmp_path / 'k3.yaml', """
base: {set: [timo_plant.duration=0.1]}
grid:
  timo_controller.k3: [100.0, 400.0]
  timo_controller.m_hat0: [0.0, 1.0]
"""))
    run_sweep(spec, tmp_path / 'b', serial=True, quiet=True)
    assert calls == [100.0, 400.0]


def test_progress_shows_the_time_left() -> None:
    """The progress line counts runs skipped and done and, from the rate since the first rows
    came back, the time left."""
    import io
    stream = io.StringIO()
    progress = Progress(10, stream=stream)
    progress.skip(2)
    progress.update([{'status': 'ok'}] * 2)
    progress.first -= 2.0                       # 2 s ago: 2 more rows took 2 s
    progress.update([{'status': 'diverged'}] * 2)
    progress.show(final=True)
    last = stream.getvalue().strip().splitlines()[-1]
    assert '6/10 runs (1 diverged' not in last and '6/10 runs (2 diverged)' in last
    assert '~4 s left' in last


_FAULTS = """
import resource, sys
from timo_offline.batch_loop import run_compiled, warm_up
from timo_offline.scenario import load_scenario
from timo_analysis.report import metrics_from_arrays
from timo_offline.sweep import keep_freed_memory
warm_up()
if sys.argv[1] == 'keep':
    assert keep_freed_memory()
scenario = load_scenario(overrides=('timo_plant.duration=5.0',))
faults = []
for _ in range(4):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    metrics_from_arrays(run_compiled(scenario, views=True), theta_desired=1.0)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(min(faults[1:]))
"""


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='glibc mallopt')
def test_a_worker_keeps_freed_memory_for_the_next_run() -> None:
    """Started as Dask's nanny starts a worker (MALLOC_TRIM_THRESHOLD_=65536, which pins glibc's
    mmap threshold at 128 KiB), a run maps and faults in every array afresh: thousands of minor
    page faults a run; after :func:`keep_freed_memory` the next run reuses the freed blocks."""
    env = {**os.environ, 'MALLOC_TRIM_THRESHOLD_': '65536'}
    counts = {}
    for mode in ('plain', 'keep'):
        done = subprocess.run([sys.executable, '-c', _FAULTS, mode], env=env, check=True,
                              capture_output=True, text=True, timeout=120)
        counts[mode] = int(done.stdout.split()[-1])
    assert counts['plain'] > 200 and counts['keep'] < counts['plain'] / 20, counts
