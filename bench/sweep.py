"""Benchmark of the compiled batch loop and of ``timo sweep`` (issues 13 and 19).

Measures, in one run:

* the paper scenario (N = 20, 38000 periods, every array kept) through the compiled loop
  (``timo_offline.batch_loop.run_compiled``, after a warm-up call; median of 7) and through
  the Python reference loop of ``timo sim`` (``closed_loop.run_scenario``; median of 3), and
  checks that both records are equal bit for bit;
* the Monte Carlo of ``src/timo_offline/config/plant_pm50.sweep.yaml`` (±50 % plant
  parameters, paper gains, full 19 s runs, stability conditions per run) with 200 and with
  2,000 runs, each serially in this process (``run_sweep(serial=True)``) and on a
  ``LocalCluster`` of 2 single-threaded worker processes; the tables must agree.  Serial and
  parallel run under the same BLAS thread limit: one thread (``run_sweep(serial=True)`` holds
  ``threadpoolctl.threadpool_limits(1)``, Dask's nanny starts its workers with
  OMP/MKL/OPENBLAS_NUM_THREADS=1, and the sweep's workers set the limit too).  The 200-run
  LocalCluster sweep is ``run_sweep()`` in this process, the 2,000-run one is the ``timo
  sweep`` command (``--no-plots``), whose process tree (the command, the nannies, the
  workers) is sampled every 0.1 s for its resident memory (RSS; PSS every 5 s: reading smaps
  is dear, and the sampler runs in this process, outside the tree, where its CPU would come
  from the workers uncounted; each phase prints this process's CPU and its sampler's).  Each
  LocalCluster time is the whole call: cluster start, worker warm-up, runs, shutdown;
* where a run's wall time goes, from the rows of the 200-run serial sweep: the compiled loop
  (``simulation_s``), the stability search and linearised loop (``stability_s``), the metrics
  (``metrics_s``), the rest of the row in the worker, and the sweep's own bookkeeping in the
  process that runs it (points, rows to disk, progress: the serial time not inside a row).

The last line is

    RESULT run_s_compiled=<s> speedup=<x> sweep_runs_per_s=<n> parallel_efficiency=<x>
    overhead_fraction=<x> peak_rss_mib=<n>

with ``sweep_runs_per_s`` and ``parallel_efficiency`` (serial time / (2 × LocalCluster
time), wall clock) of the 2,000-run sweep (printed beside it, secondary and not in the
RESULT: serial time / (LocalCluster time × (2 − the CPUs other processes used meanwhile))),
``overhead_fraction`` the median over the 200 serial runs of
(run wall time − simulation + the run's share of the bookkeeping) / simulation, and
``peak_rss_mib`` the peak of the ``timo sweep`` process tree (sum of RSS, shared pages counted
in each process).  Targets (issue 19): sweep_runs_per_s >= 15, parallel_efficiency >= 0.85,
overhead_fraction <= 0.5, peak_rss_mib <= 1024; and (issue 13) speedup >= 20,
run_s_compiled <= 0.1.  A miss is reported as MISS; the exit status stays 0 (a measurement,
not a test).  Run from the repo on a quiet machine: ``.venv/bin/python bench/sweep.py``
(``--quick``: 200 runs only).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SWEEP_FILE = REPO / 'src' / 'timo_offline' / 'config' / 'plant_pm50.sweep.yaml'
WORKERS = 2
ENVIRONMENT = ('simulation_s', 'stability_s', 'metrics_s', 'wall_time_s', 'worker')


def _timed(function, *args, **kwargs):
    start = time.perf_counter()
    value = function(*args, **kwargs)
    return time.perf_counter() - start, value


def _load() -> str:
    return ' '.join(f'{x:.2f}' for x in os.getloadavg())


def _comparable(rows):
    return [{k: v for k, v in r.items() if k not in ENVIRONMENT} for r in rows]


class Usage:
    """What a process tree used while a phase ran: its peak RSS (summed over the processes,
    sampled every 0.1 s) and PSS (a page shared by k processes counts 1/k in each: the RSS sum
    counts the shared libraries, numba's LLVM among them, in every process; sampled every
    5 s: it reads every process's smaps, ~18 ms of CPU a sample for timo sweep's tree of 5
    processes; with it every 0.1 s the sampler took 18 % of a CPU, now ~2 %), its
    CPU seconds (per process, the last value seen: a worker that exits keeps what it used),
    the CPU of this bench process and of its sampling thread, and the CPU the rest of the
    machine used meanwhile (/proc/stat's busy time minus the tree's and this process's): on a
    shared machine, what the wall-clock efficiency cannot be separated from."""

    RSS_PERIOD = 0.1
    TREE_EVERY = 10                     # samples: the tree's process list every 1 s
    PSS_EVERY = 50                      # samples: PSS every 5 s (it is flat once runs go)

    def __init__(self, pid: int | None = None) -> None:
        import psutil
        self.root = psutil.Process(pid)
        self.inside = self.root.pid == os.getpid()     # this process is part of the tree
        self.procs = [self.root]
        self.peak = self.peak_pss = self.peak_root = 0
        self.cpu: dict[int, tuple[float, float]] = {}
        self.stop_event = threading.Event()
        self.start_busy = _machine_busy()
        self.start_own = time.process_time()
        self.sampler = 0.0
        self.start = time.perf_counter()
        self._sample(full=True)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _sample(self, full: bool, tree: bool = True) -> None:
        import psutil
        if tree or full:
            try:
                self.procs = [self.root, *self.root.children(recursive=True)]
            except psutil.Error:
                pass
        total = pss = 0
        for proc in self.procs:
            try:
                times = proc.cpu_times()
                if full:
                    info = proc.memory_full_info()
                    pss += getattr(info, 'pss', info.rss)
                else:
                    info = proc.memory_info()
            except psutil.Error:
                continue
            used = times.user + times.system
            first = self.cpu.get(proc.pid, (used, used))[0]
            self.cpu[proc.pid] = (first, used)
            total += info.rss
            if proc.pid == self.root.pid:
                self.peak_root = max(self.peak_root, info.rss)
        self.peak = max(self.peak, total)
        if full:
            self.peak_pss = max(self.peak_pss, pss)

    def _run(self) -> None:
        start = time.thread_time()
        count = 0
        while not self.stop_event.wait(self.RSS_PERIOD):
            count += 1
            self._sample(full=count % self.PSS_EVERY == 0, tree=count % self.TREE_EVERY == 0)
        self.sampler = time.thread_time() - start

    def close(self) -> Usage:
        self.stop_event.set()
        self.thread.join()
        self._sample(full=True)
        self.wall = time.perf_counter() - self.start
        self.mine = sum(last - first for first, last in self.cpu.values())
        self.own = time.process_time() - self.start_own
        busy = _machine_busy() - self.start_busy
        others = busy - self.mine - (0.0 if self.inside else self.own)
        self.outside = max(0.0, others) / self.wall
        return self

    def own_text(self) -> str:
        """This bench process's CPU during the phase, and its sampler's share."""
        where = 'in the tree' if self.inside else 'outside the tree'
        return (f'bench process {self.own:.2f} CPU s ({where}; its sampler thread '
                f'{self.sampler:.2f} s)')


def _machine_busy() -> float:
    """CPU seconds the machine has been busy (all CPUs, /proc/stat)."""
    with open('/proc/stat') as stat:
        fields = [int(x) for x in stat.readline().split()[1:8]]
    return (sum(fields) - fields[3] - fields[4]) / os.sysconf('SC_CLK_TCK')


def one_run() -> tuple[float, float, bool]:
    import numpy as np

    from timo_offline.batch_loop import run_compiled, warm_up
    from timo_offline.closed_loop import run_scenario
    from timo_offline.scenario import load_scenario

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
    print(f'paper scenario, compiled: {run_s_compiled:.4f} s (median of 7; '
          f'{" ".join(f"{t:.4f}" for t in compiled_times)})')
    print(f'paper scenario, Python:   {run_s_python:.3f} s (median of 3; '
          f'{" ".join(f"{t:.3f}" for t in python_times)})')
    print(f'records equal bit for bit: {equal}; speedup {run_s_python / run_s_compiled:.1f}x')
    return run_s_compiled, run_s_python, equal


def split(serial) -> float:
    """Where a run's wall time went (the serial sweep's rows); returns overhead_fraction."""
    rows = serial.rows
    n = len(rows)
    inside = sum(r['wall_time_s'] for r in rows)
    driver = (serial.seconds - inside) / n           # the sweep's own work per run
    parts = {name: statistics.median(r[name] for r in rows)
             for name in ('simulation_s', 'stability_s', 'metrics_s', 'wall_time_s')}
    rest = statistics.median(r['wall_time_s'] - r['simulation_s'] - r['stability_s']
                             - r['metrics_s'] for r in rows)
    fractions = [(r['wall_time_s'] - r['simulation_s'] + driver) / r['simulation_s']
                 for r in rows]
    total = parts['wall_time_s'] + driver
    print(f'a run, median of {n} (serial): ' + ', '.join(
        f'{label} {1e3 * value:.1f} ms ({100 * value / total:.0f} %)' for label, value in (
            ('simulation', parts['simulation_s']), ('stability', parts['stability_s']),
            ('metrics', parts['metrics_s']), ('rest of the row', rest),
            ('sweep bookkeeping', driver))) + f'; total {1e3 * total:.1f} ms')
    return statistics.median(fractions)


def monte_carlo(spec, folder: Path, runs: int, cli: bool) -> dict:
    """The sweep with ``runs`` samples serially and on LocalCluster(2)."""
    from timo_offline.sweep import SweepResult, load_sweep, points, run_sweep

    spec = dataclasses.replace(spec, samples=runs)
    usage = Usage()
    serial = run_sweep(spec, folder / f'serial{runs}', serial=True, quiet=True)
    usage.close()
    print(f'  serial {runs}: {serial.seconds:.1f} s ({runs / serial.seconds:.1f} runs/s), '
          f'{usage.mine:.1f} CPU s; other processes used {usage.outside:.2f} CPUs meanwhile; '
          f'{usage.own_text()}')
    out = {'serial': serial, 'serial_cpu': usage.mine}
    if cli:
        path = folder / f'pm50_{runs}.sweep.yaml'
        path.write_text(SWEEP_FILE.read_text().replace('samples: 200', f'samples: {runs}'))
        command = [sys.executable, '-m', 'timo_cli.cli', 'sweep', str(path), '--out',
                   str(folder / f'cluster{runs}'), '--workers', str(WORKERS), '--quiet',
                   '--no-plots']
        start = time.perf_counter()
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)
        usage = Usage(process.pid)
        _, stderr = process.communicate()
        seconds = time.perf_counter() - start
        usage.close()
        if process.returncode != 0:
            raise SystemExit(f'timo sweep failed: {stderr}')
        rows = SweepResult(folder / f'cluster{runs}', spec, _ids(points(load_sweep(path))), 0,
                           0, seconds, WORKERS, 'timo sweep').rows
        print(f'  timo sweep --workers {WORKERS} {runs}: {seconds:.1f} s (the command, '
              f'interpreter start included; {runs / seconds:.1f} runs/s), {usage.mine:.1f} CPU s '
              f'(command and workers); other processes used {usage.outside:.2f} CPUs; peak '
              f'RSS {usage.peak / 2**20:.0f} MiB for the process tree (PSS '
              f'{usage.peak_pss / 2**20:.0f} MiB), {usage.peak_root / 2**20:.0f} MiB the '
              f'command itself; {usage.own_text()}')
        out.update(seconds=seconds, rows=rows, peak=usage.peak / 2**20, cpu=usage.mine,
                   outside=usage.outside)
    else:
        usage = Usage()
        parallel = run_sweep(spec, folder / f'cluster{runs}', workers=WORKERS, quiet=True)
        usage.close()
        print(f'  LocalCluster({parallel.workers}) {runs}: {parallel.seconds:.1f} s in '
              f'{parallel.batches} batches ({runs / parallel.seconds:.1f} runs/s; worker '
              f'warm-up {max(parallel.warm_seconds.values(), default=float("nan")):.2f} s), '
              f'{usage.mine:.1f} CPU s (this process and the workers); other processes used '
              f'{usage.outside:.2f} CPUs; {usage.own_text()}')
        out.update(seconds=parallel.seconds, rows=parallel.rows, cpu=usage.mine,
                   outside=usage.outside)
    out['same'] = _comparable(serial.rows) == _comparable(out['rows'])
    out['efficiency'] = serial.seconds / (WORKERS * out['seconds'])
    # secondary: against the CPUs the rest of the machine left the workers
    available = max(WORKERS - out['outside'], 1e-9)
    out['efficiency_available'] = serial.seconds / (out['seconds'] * available)
    print(f'  tables equal: {out["same"]}; parallel efficiency {out["efficiency"]:.2f} '
          f'(wall clock, the RESULT figure; secondary, against the {available:.2f} CPUs the '
          f'other processes left: {out["efficiency_available"]:.2f}; CPU: serial / parallel '
          f'{out["serial_cpu"] / out["cpu"]:.2f})')
    return out


def _ids(points):
    from timo_offline.sweep import RunIds
    ids = RunIds()
    for p in points:
        ids.append(p.run_id)
    return ids


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='the 200-run sweep only')
    args = parser.parse_args()
    from timo_offline.sweep import load_sweep

    print(f'bench/sweep.py: {os.cpu_count()} CPUs, load average {_load()}')
    run_s_compiled, run_s_python, equal = one_run()
    speedup = run_s_python / run_s_compiled
    spec = load_sweep(SWEEP_FILE)
    with tempfile.TemporaryDirectory(prefix='timo-bench-sweep-') as name:
        folder = Path(name)
        print('Monte Carlo plant_pm50, stability on:')
        small = monte_carlo(spec, folder, 200, cli=False)
        overhead = split(small['serial'])
        large = None if args.quick else monte_carlo(spec, folder, 2000, cli=True)
    headline = large or small
    rate = len(headline['rows']) / headline['seconds']
    efficiency = headline['efficiency']
    peak = large['peak'] if large else float('nan')
    print(f'load average at the end: {_load()}')
    checks = (('speedup >= 20', speedup >= 20), ('run_s_compiled <= 0.1', run_s_compiled <= 0.1),
              ('records equal', equal), ('tables equal', small['same'] and (
                  large is None or large['same'])),
              ('sweep_runs_per_s >= 15', rate >= 15),
              ('parallel_efficiency >= 0.85', efficiency >= 0.85),
              ('overhead_fraction <= 0.5', overhead <= 0.5),
              ('peak_rss_mib <= 1024', peak <= 1024))
    for name, ok in checks:
        print(f'{"PASS" if ok else "MISS"} {name}')
    print(f'200 runs: parallel_efficiency={small["efficiency"]:.2f} '
          f'sweep_runs_per_s={200 / small["seconds"]:.2f} (cluster start, warm-up and stop: '
          '~4-5 s of these)')
    print(f'RESULT run_s_compiled={run_s_compiled:.4f} speedup={speedup:.1f} '
          f'sweep_runs_per_s={rate:.2f} parallel_efficiency={efficiency:.2f} '
          f'overhead_fraction={overhead:.2f} peak_rss_mib={peak:.0f}')
    return 0


if __name__ == '__main__':          # Dask's LocalCluster spawns its workers: guard needed
    raise SystemExit(main())
