"""Benchmark of the compiled batch loop and of ``timo sweep`` on Dask (issue 13).

Measures, in one run:

* the paper scenario (N = 20, 38000 periods, every array kept) through the compiled loop
  (``timo_offline.batch_loop.run_compiled``, after a warm-up call; median of 7) and through
  the Python reference loop of ``timo sim`` (``closed_loop.run_scenario``; median of 3), and
  checks that both records are equal bit for bit;
* the 200-run Monte Carlo of ``src/timo_offline/config/plant_pm50.sweep.yaml`` (±50 % plant
  parameters, paper gains, full 19 s runs, stability conditions per run) serially in this
  process (``run_sweep(serial=True)``) and on a ``LocalCluster`` of 2 single-threaded worker
  processes (``run_sweep()``, the default of ``timo sweep``), and checks the two tables agree.
  The LocalCluster time is the whole of ``run_sweep``: cluster start, worker warm-up, runs,
  shutdown.

The last line is

    RESULT run_s_compiled=<s> run_s_python=<s> speedup=<x> sweep_runs_per_s=<n>
    parallel_efficiency=<serial time / (workers × sweep time)>

(one line).  Targets: speedup >= 20, run_s_compiled <= 0.1, parallel_efficiency >= 0.8 on 2
workers.  A miss is reported as MISS; the exit status stays 0 (a measurement, not a test).
Run from the repo: ``.venv/bin/python bench/sweep.py`` (or ``make bench``).
"""
from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SWEEP_FILE = REPO / 'src' / 'timo_offline' / 'config' / 'plant_pm50.sweep.yaml'
WORKERS = 2


def _timed(function, *args, **kwargs):
    start = time.perf_counter()
    value = function(*args, **kwargs)
    return time.perf_counter() - start, value


def main() -> int:
    import numpy as np

    from timo_offline.batch_loop import run_compiled, warm_up
    from timo_offline.closed_loop import run_scenario
    from timo_offline.scenario import load_scenario
    from timo_offline.sweep import load_sweep, run_sweep

    print(f'bench/sweep.py: {os.cpu_count()} CPUs, load average '
          f'{" ".join(f"{x:.2f}" for x in os.getloadavg())}')
    print(f'warm-up (load or compile the compiled loop): {warm_up():.2f} s')
    scenario = load_scenario()
    compiled_times = []
    for _ in range(7):
        seconds, compiled = _timed(run_compiled, scenario)
        compiled_times.append(seconds)
    python_times = []
    for _ in range(3):
        seconds, reference = _timed(run_scenario, scenario)
        python_times.append(seconds)
    equal = all(np.array_equal(reference[k], compiled[k], equal_nan=reference[k].dtype.kind == 'f')
                for k in reference)
    run_s_compiled = statistics.median(compiled_times)
    run_s_python = statistics.median(python_times)
    speedup = run_s_python / run_s_compiled
    print(f'paper scenario, compiled: {run_s_compiled:.4f} s (median of 7; '
          f'{" ".join(f"{t:.4f}" for t in compiled_times)})')
    print(f'paper scenario, Python:   {run_s_python:.3f} s (median of 3; '
          f'{" ".join(f"{t:.3f}" for t in python_times)})')
    print(f'records equal bit for bit: {equal}; speedup {speedup:.1f}x')

    spec = load_sweep(SWEEP_FILE)
    with tempfile.TemporaryDirectory(prefix='timo-bench-sweep-') as folder:
        serial = run_sweep(spec, Path(folder) / 'serial', serial=True, quiet=True)
        parallel = run_sweep(spec, Path(folder) / 'parallel', workers=WORKERS, quiet=True)
    runs = len(parallel.rows)
    drop = ('wall_time_s', 'worker')
    same = [{k: v for k, v in r.items() if k not in drop} for r in serial.rows] == [
        {k: v for k, v in r.items() if k not in drop} for r in parallel.rows]
    per_run = statistics.median(r['wall_time_s'] for r in serial.rows)
    efficiency = serial.seconds / (parallel.workers * parallel.seconds)
    rate = runs / parallel.seconds
    print(f'Monte Carlo {runs} runs: serial {serial.seconds:.1f} s ({per_run:.3f} s a run, '
          f'median), LocalCluster({parallel.workers}) {parallel.seconds:.1f} s in '
          f'{parallel.batches} batches (worker warm-up '
          f'{max(parallel.warm_seconds.values(), default=float("nan")):.2f} s); tables equal: '
          f'{same}')
    print(f'load average at the end: {" ".join(f"{x:.2f}" for x in os.getloadavg())}')
    for name, ok in (('speedup >= 20', speedup >= 20), ('run_s_compiled <= 0.1',
                                                         run_s_compiled <= 0.1),
                     ('parallel_efficiency >= 0.8', efficiency >= 0.8)):
        print(f'{"PASS" if ok else "MISS"} {name}')
    print(f'RESULT run_s_compiled={run_s_compiled:.4f} run_s_python={run_s_python:.3f} '
          f'speedup={speedup:.1f} sweep_runs_per_s={rate:.2f} '
          f'parallel_efficiency={efficiency:.2f}')
    return 0


if __name__ == '__main__':          # Dask's LocalCluster spawns its workers: guard needed
    raise SystemExit(main())
