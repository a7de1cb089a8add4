"""Benchmark of the controller plug-ins and of ``timo compare`` (issue 25).

Measures, in one process:

* the paper's scenario (19 s, 38000 periods, every array kept) through the compiled batch loop
  with the paper's controller as a plug-in (``batch_loop.run_compiled``) and with
  ``pd_boundary`` (median of 7 after a warm-up each);
* ``plugin_overhead``: the paper's run through the plug-in API (``run_compiled``) divided by
  the same run through the direct call of the laws (``batch_loop.run_compiled_direct``, the
  loop before the API, kept for this), interleaved, medians of 7, in this process; the two
  records must be equal bit for bit;
* ``python_plugin_us_per_period``: a plug-in without a compiled form (:class:`PythonPD`, a
  hub PD in plain Python, loaded by its path as a user's would be) through the Python loop
  ``closed_loop.run_scenario`` over the paper's 19 s, wall time per control period (the
  whole period: plant step, measurement, the plug-in's step and its checks, the record;
  median of 3); its own ``step`` alone is printed beside it;
* ``compare_runs_per_s``: ``timo compare``'s sweep form (``compare.compare_sweep``) for
  paper, pd_boundary and lqg over the 200 draws of
  ``src/timo_offline/config/plant_pm50.sweep.yaml`` on a LocalCluster of 2 workers: runs
  done (600) over the whole call (cluster start and stop included), against
  ``sweep_runs_per_s`` of the same sweep for the paper's controller alone
  (``sweep.run_sweep``, LocalCluster(2), 200 runs, whole call, bench/sweep.py's 200-run
  figure) measured in the same run.

The last line is

    RESULT paper_run_s_compiled=<s> pd_boundary_run_s_compiled=<s>
    python_plugin_us_per_period=<µs> compare_runs_per_s=<n> plugin_overhead=<x>

Targets (issue 25): plugin_overhead <= 1.05, compare_runs_per_s >= 0.8 × sweep_runs_per_s.
A miss is printed as MISS; the exit status stays 0 (a measurement, not a test).  Run from the
repo on a quiet machine: ``.venv/bin/python bench/controllers.py`` (``--quick``: 40 draws
instead of 200).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SWEEP_FILE = REPO / 'src' / 'timo_offline' / 'config' / 'plant_pm50.sweep.yaml'
WORKERS = 2
CONTROLLERS = ('paper', 'pd_boundary', 'lqg')


class PythonPD:
    """A hub PD in plain Python: the plug-in a user writes first (no compiled form)."""

    parameters = {'kp': 280.0, 'kd': 81.0}

    def __init__(self, params, period):
        self.kp, self.kd = params['kp'], params['kd']

    def step(self, t, measurement):
        e = measurement[0] - 1.0471975511965976
        return 0.0, -self.kp * e - self.kd * measurement[1], 0.0


def _load() -> str:
    return ' '.join(f'{x:.2f}' for x in os.getloadavg())


def _median_time(function, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def compiled_runs() -> tuple[float, float, float, bool]:
    """(paper s, pd_boundary s, plugin_overhead, records equal)."""
    import numpy as np

    from timo_offline.batch_loop import run_compiled, run_compiled_direct
    from timo_offline.scenario import Scenario

    paper = Scenario()
    pd_boundary = dataclasses.replace(paper, controller='pd_boundary')
    via_api, direct = run_compiled(paper), run_compiled_direct(paper)     # warm-up
    equal = all(np.array_equal(via_api[k], direct[k], equal_nan=True) for k in direct
                if k in via_api and np.asarray(direct[k]).dtype.kind in 'fb')
    run_compiled(pd_boundary)
    api_times, direct_times = [], []
    for _ in range(7):                          # interleaved: the same machine state for both
        start = time.perf_counter()
        run_compiled(paper)
        api_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        run_compiled_direct(paper)
        direct_times.append(time.perf_counter() - start)
    paper_s = statistics.median(api_times)
    overhead = paper_s / statistics.median(direct_times)
    pd_s = _median_time(lambda: run_compiled(pd_boundary), 7)
    direct_s = statistics.median(direct_times)
    print(f'  paper via the plug-in API {paper_s:.4f} s, direct {direct_s:.4f} s (overhead '
          f'{overhead:.3f}); records equal: {equal}; pd_boundary {pd_s:.4f} s')
    return paper_s, pd_s, overhead, equal


def python_plugin() -> float:
    """µs per period of the Python loop with :class:`PythonPD`."""
    import numpy as np

    from timo_controller_node.plugins import Controller
    from timo_offline.closed_loop import run_scenario
    from timo_offline.scenario import Scenario

    spec = f'{Path(__file__).resolve()}:PythonPD'
    scenario = dataclasses.replace(Scenario(), controller=spec)
    seconds = _median_time(lambda: run_scenario(scenario), 3)
    per_period = seconds / (scenario.periods + 1) * 1e6
    controller = Controller(spec, {}, scenario.control_period)
    y = np.zeros(10)
    n = 20000
    start = time.perf_counter()
    for k in range(n):
        controller.step(k * 5e-4, y)
    step_us = (time.perf_counter() - start) / n * 1e6
    print(f'  Python plug-in: {seconds:.2f} s for the 19 s run, {per_period:.1f} µs a period '
          f'(its step through the checked Controller alone: {step_us:.2f} µs)')
    return per_period


def sweeps(draws: int) -> tuple[float, float]:
    """(compare_runs_per_s, sweep_runs_per_s) on LocalCluster(2)."""
    from timo_offline.compare import compare_sweep
    from timo_offline.sweep import load_sweep, run_sweep

    spec = dataclasses.replace(load_sweep(SWEEP_FILE), samples=draws)
    with tempfile.TemporaryDirectory(prefix='timo-bench-controllers-') as name:
        folder = Path(name)
        start = time.perf_counter()
        single = run_sweep(spec, folder / 'sweep', workers=WORKERS, quiet=True)
        sweep_s = time.perf_counter() - start
        sweep_rate = len(single.rows) / sweep_s
        start = time.perf_counter()
        document = compare_sweep(spec, CONTROLLERS, folder / 'compare', workers=WORKERS,
                                 quiet=True, plots=False)
        compare_s = time.perf_counter() - start
    runs = sum(c['runs'] for c in document['controllers'].values())
    compare_rate = runs / compare_s
    print(f'  timo sweep, paper alone: {len(single.rows)} runs in {sweep_s:.1f} s '
          f'({sweep_rate:.2f} runs/s)')
    print(f'  timo compare {",".join(CONTROLLERS)}: {runs} runs in {compare_s:.1f} s '
          f'({compare_rate:.2f} runs/s); ' + '; '.join(
              f'{n}: {c["ok"]} ok, {c["diverged"]} diverged, {c["failed"]} failed, success '
              f'{c["success_rate"]:.2f}, {c["seconds"]:.1f} s'
              for n, c in document['controllers'].items()))
    return compare_rate, sweep_rate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='40 draws instead of 200')
    args = parser.parse_args()
    print(f'bench/controllers.py: {os.cpu_count()} CPUs, load average {_load()}')
    paper_s, pd_s, overhead, equal = compiled_runs()
    python_us = python_plugin()
    compare_rate, sweep_rate = sweeps(40 if args.quick else 200)
    print(f'load average at the end: {_load()}')
    for name, ok in (('plugin_overhead <= 1.05', overhead <= 1.05),
                     ('records equal (plug-in API and direct)', equal),
                     ('compare_runs_per_s >= 0.8 sweep_runs_per_s',
                      compare_rate >= 0.8 * sweep_rate)):
        print(f'{"PASS" if ok else "MISS"} {name}')
    print(f'sweep_runs_per_s={sweep_rate:.2f} (compare / sweep = {compare_rate / sweep_rate:.2f})')
    print(f'RESULT paper_run_s_compiled={paper_s:.4f} pd_boundary_run_s_compiled={pd_s:.4f} '
          f'python_plugin_us_per_period={python_us:.1f} compare_runs_per_s={compare_rate:.2f} '
          f'plugin_overhead={overhead:.3f}')
    return 0


if __name__ == '__main__':          # Dask's LocalCluster spawns its workers: guard needed
    raise SystemExit(main())
