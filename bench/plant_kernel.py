"""Benchmark of the plant's finite-difference kernel (timo_sim_node.core.kernel.advance).

Measures, in one run:

* warm throughput of the numba kernel at N = 20, 40, 80, 160 segments on the paper's
  38000-step scenario (19 s at Δt = 0.5 ms), two ways:
  - ``Plant.advance``: the whole call as the nodes use it, including the numpy evaluation of
    the disturbance table (eqs. 61-62) for the 38001 sample times;
  - raw kernel: ``kernel.advance`` called directly with a precomputed disturbance table;
* the plain numpy reference (``backend='numpy'``) at N = 20, over fewer steps, scaled;
* start-up: a fresh interpreter importing the plant and making its first ``advance`` call,
  once with an empty numba cache (cold: compiles) and then with that cache populated (cached).

Timing is the best of several repeats with time.perf_counter after a warm-up call; the state is
reset to the paper's initial state (untimed) before every repeat.  The last line is

    RESULT steps_per_s_N20=<x> ratio_vs_numpy=<y> cold_compile_s=<a> cached_start_s=<b>

Run from anywhere: ``.venv/bin/python bench/plant_kernel.py`` (or ``make bench``).  A miss of a
target is reported as MISS, but the exit status stays 0: this is a benchmark, not a test.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SRC_PATHS = [str(REPO / 'src' / name)
             for name in ('timo_msgs_py', 'timo_sim_node', 'timo_controller_node')]
for _path in reversed(SRC_PATHS):
    if _path not in sys.path:
        sys.path.insert(0, _path)

SCENARIO_STEPS = 38000          # the paper's scenario: 19 s at Δt = 0.5 ms
PAPER_DT = 0.5e-3
SEGMENTS = (20, 40, 80, 160)
REPEATS = 10                    # best of: the 2-core box is shared, single repeats are noisy
NUMPY_STEPS = 2000              # the numpy reference is timed on fewer steps and scaled
NUMPY_REPEATS = 3
CACHED_STARTS = 3               # cached start-ups measured; the median is reported
COMMAND = (0.0, 0.0, 0.0)

# Targets of the issue (2-core machine).
TARGET_STEPS_PER_S_N20 = 2.0e6
TARGET_SCENARIO_S_N20 = 20e-3
TARGET_GROWTH_PER_DOUBLING = 2.2
TARGET_RATIO_VS_NUMPY = 30.0
TARGET_CACHED_START_S = 1.0

# Start-up child: run as ``python -c CHILD`` with BENCH_T0 = time.time() taken by the parent
# just before the spawn, so that ``total_s`` covers interpreter start, imports (numpy, numba,
# the plant), loading or compiling the kernel, and the first Plant.advance call.
CHILD = r'''
import time
t_script = time.time()
import json, os, sys
t0 = float(os.environ['BENCH_T0'])
sys.path[:0] = json.loads(os.environ['BENCH_PATHS'])
from timo_sim_node.core import Plant, PlantParameters
from timo_sim_node.core import kernel
t_import = time.time()
plant = Plant(PlantParameters(segments=20, time_step=0.5e-3), disturbance='paper',
              backend='numba')
plant.advance(1, (0.0, 0.0, 0.0))
t_first = time.time()
stats = kernel.advance.stats
print(json.dumps({
    'interpreter_s': t_script - t0,
    'import_s': t_import - t_script,
    'first_call_s': t_first - t_import,
    'total_s': t_first - t0,
    'cache_hits': sum(stats.cache_hits.values()),
    'cache_misses': sum(stats.cache_misses.values()),
    'cache_path': stats.cache_path,
}))
'''


def cpu_model() -> str:
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as f:
            for line in f:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return 'unknown'


def startup(cache_dir: str) -> dict:
    """One fresh interpreter with NUMBA_CACHE_DIR = cache_dir; the child's timings."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, BENCH_PATHS=json.dumps(SRC_PATHS))
    env['BENCH_T0'] = repr(time.time())
    out = subprocess.run([sys.executable, '-c', CHILD], env=env, check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def cache_files(cache_dir: str) -> list[str]:
    return sorted(str(p.relative_to(cache_dir)) for p in Path(cache_dir).rglob('*')
                  if p.suffix in ('.nbi', '.nbc'))


def best_time(fn, repeats: int, before=None) -> float:
    """Best wall time of ``fn()`` over ``repeats`` calls; ``before()`` runs untimed first."""
    best = float('inf')
    for _ in range(repeats):
        if before is not None:
            before()
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    import numba
    import numpy as np

    from timo_sim_node.core import Plant, PlantParameters, kernel, paper_initial_state
    from timo_sim_node.core.disturbances import paper_disturbance

    print('plant kernel benchmark  (timo_sim_node.core.kernel.advance)')
    print(f'machine : processor={platform.processor()!r} cpu_count={os.cpu_count()} '
          f'cpu_model={cpu_model()!r}')
    print(f'software: python {platform.python_version()}, numba {numba.__version__}, '
          f'numpy {np.__version__}, {platform.system()} {platform.release()}')
    print(f'scenario: {SCENARIO_STEPS} steps, paper disturbance, zero command; '
          f'best of {REPEATS} after a warm-up call')
    print()

    # ---- start-up: cold (empty cache) then cached --------------------------------------
    with tempfile.TemporaryDirectory(prefix='numba-cache-bench-') as cache_dir:
        cold = startup(cache_dir)
        files = cache_files(cache_dir)
        cached_runs = [startup(cache_dir) for _ in range(CACHED_STARTS)]
    cached = sorted(cached_runs, key=lambda r: r['total_s'])[len(cached_runs) // 2]
    cold_compile_s = cold['total_s']
    cached_start_s = cached['total_s']
    cold_ok = (cold['cache_misses'] >= 1 and cold['cache_hits'] == 0
               and str(cold['cache_path']).startswith(cache_dir) and bool(files))
    cached_ok = all(r['cache_hits'] >= 1 and r['cache_misses'] == 0 for r in cached_runs)
    print('start-up (fresh interpreter -> end of first Plant.advance; NUMBA_CACHE_DIR = temp dir)')
    print(f'  {"run":<10} {"total s":>8} {"interp s":>9} {"import s":>9} {"1st call s":>11} '
          f'{"hits":>5} {"misses":>7}')
    for name, r in [('cold', cold)] + [(f'cached {i + 1}', r) for i, r in enumerate(cached_runs)]:
        print(f'  {name:<10} {r["total_s"]:8.3f} {r["interpreter_s"]:9.3f} {r["import_s"]:9.3f} '
              f'{r["first_call_s"]:11.3f} {r["cache_hits"]:5d} {r["cache_misses"]:7d}')
    print(f'  cold run wrote {len(files)} cache files into the empty temp dir '
          f'({", ".join(Path(f).name for f in files) or "none"})')
    print(f'  verified: cold run compiled = {cold_ok}, cached runs loaded from cache = '
          f'{cached_ok}; cached_start_s = median of {CACHED_STARTS} = {cached_start_s:.3f} s')
    print()

    # ---- warm throughput -----------------------------------------------------------------
    # Repeats are interleaved over N (round r times every N, then round r + 1), so that a burst
    # of load from elsewhere on the shared machine cannot spoil all repeats of a single N.
    cases = []
    for n in SEGMENTS:
        p = PlantParameters(segments=n, time_step=PAPER_DT)   # raises if above the bound
        plant = Plant(p, disturbance='paper', backend='numba')
        init = paper_initial_state(p)
        times = np.arange(SCENARIO_STEPS + 1) * p.time_step
        dist = np.ascontiguousarray(paper_disturbance(times))
        cmd = np.asarray(COMMAND, dtype=np.float64)
        args = (plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z, plant._inv_m,
                plant._inv_j, plant._inv_hub, plant._dz, p.bending_stiffness,
                p.shear_stiffness, p.hub_clamped, p.time_step, cmd, dist, plant._acc)
        plant.advance(SCENARIO_STEPS, COMMAND)                 # warm-up (loads the kernel)
        kernel.advance(*args)                                  # warm-up of the raw call
        cases.append((n, p, plant, init, times, args))
    best = {(n, what): float('inf') for n in SEGMENTS for what in ('plant', 'raw', 'table')}
    for _ in range(REPEATS):
        for n, _p, plant, init, times, args in cases:
            plant.reset(init)
            t = time.perf_counter()
            plant.advance(SCENARIO_STEPS, COMMAND)
            best[n, 'plant'] = min(best[n, 'plant'], time.perf_counter() - t)
            plant.reset(init)
            t = time.perf_counter()
            kernel.advance(*args)
            best[n, 'raw'] = min(best[n, 'raw'], time.perf_counter() - t)
            t = time.perf_counter()
            paper_disturbance(times)
            best[n, 'table'] = min(best[n, 'table'], time.perf_counter() - t)
    rows = [(n, p.time_step, best[n, 'plant'], best[n, 'raw'], best[n, 'table'])
            for n, p, *_ in cases]

    # ---- numpy reference at N = 20 ---------------------------------------------------------
    p20 = PlantParameters(segments=20, time_step=PAPER_DT)
    ref = Plant(p20, disturbance='paper', backend='numpy')
    init20 = paper_initial_state(p20)
    ref.advance(50, COMMAND)
    t_np = best_time(lambda: ref.advance(NUMPY_STEPS, COMMAND), NUMPY_REPEATS,
                     lambda: ref.reset(init20))
    ns_np = t_np / NUMPY_STEPS * 1e9
    # Same bits check: numba vs numpy after the NUMPY_STEPS just timed.
    chk = Plant(p20, disturbance='paper', backend='numba')
    chk.advance(NUMPY_STEPS, COMMAND)
    agree = max(float(np.max(np.abs(chk.w - ref.w))), float(np.max(np.abs(chk.phi - ref.phi))),
                float(np.max(np.abs(chk.hub - ref.hub))))

    print('warm throughput, numba kernel (Plant.advance includes the disturbance table; raw = '
          'kernel.advance with a precomputed table)')
    print(f'  {"N":>4} {"dt s":>8} {"scen ms":>8} {"steps/s":>11} {"ns/step":>8} '
          f'{"ns/st/node":>10} {"growth":>7} | {"raw ms":>7} {"raw steps/s":>12} '
          f'{"raw ns/st":>9} {"raw growth":>10} | {"table ms":>8}')
    growth, raw_growth = [], []
    prev = prev_raw = None
    for n, dt, t_plant, t_raw, t_dist in rows:
        ns, ns_raw = t_plant / SCENARIO_STEPS * 1e9, t_raw / SCENARIO_STEPS * 1e9
        g = ns / prev if prev else None
        gr = ns_raw / prev_raw if prev_raw else None
        if g is not None:
            growth.append(g)
            raw_growth.append(gr)
        print(f'  {n:4d} {dt:8.2e} {t_plant * 1e3:8.2f} {SCENARIO_STEPS / t_plant:11,.0f} '
              f'{ns:8.1f} {ns / (n + 1):10.2f} {"" if g is None else f"{g:.2f}":>7} | '
              f'{t_raw * 1e3:7.2f} {SCENARIO_STEPS / t_raw:12,.0f} {ns_raw:9.1f} '
              f'{"" if gr is None else f"{gr:.2f}":>10} | {t_dist * 1e3:8.2f}')
        prev, prev_raw = ns, ns_raw
    print('  (growth = cost per step / cost per step at the previous N; N doubles each row. '
          'ns/st/node uses N+1 nodes. table ms = paper_disturbance on the 38001 times alone)')
    print()
    _, _, t20, t20_raw, _ = rows[0]
    steps_per_s = SCENARIO_STEPS / t20
    ratio = ns_np / (t20 / SCENARIO_STEPS * 1e9)
    ratio_raw = ns_np / (t20_raw / SCENARIO_STEPS * 1e9)
    print(f'numpy reference, N = 20: best of {NUMPY_REPEATS} x {NUMPY_STEPS} steps = '
          f'{t_np * 1e3:.1f} ms -> {ns_np:,.0f} ns/step, {1e9 / ns_np:,.0f} steps/s, '
          f'scenario ~{ns_np * SCENARIO_STEPS * 1e-9:.2f} s')
    print(f'  numba/numpy speed-up at N = 20: {ratio:.1f}x (Plant.advance), '
          f'{ratio_raw:.1f}x (raw kernel); max |numba - numpy| after {NUMPY_STEPS} steps = '
          f'{agree:.1e}')
    print()

    def mark(ok: bool) -> str:
        return 'PASS' if ok else 'MISS'

    checks = [
        (f'steps/s at N=20 >= {TARGET_STEPS_PER_S_N20:,.0f}',
         steps_per_s >= TARGET_STEPS_PER_S_N20, f'{steps_per_s:,.0f}'),
        (f'scenario at N=20 < {TARGET_SCENARIO_S_N20 * 1e3:.0f} ms', t20 < TARGET_SCENARIO_S_N20,
         f'{t20 * 1e3:.2f} ms'),
        (f'raw kernel growth per doubling <= {TARGET_GROWTH_PER_DOUBLING}',
         all(g <= TARGET_GROWTH_PER_DOUBLING for g in raw_growth),
         ' '.join(f'{g:.2f}' for g in raw_growth)),
        (f'Plant.advance growth per doubling <= {TARGET_GROWTH_PER_DOUBLING}',
         all(g <= TARGET_GROWTH_PER_DOUBLING for g in growth),
         ' '.join(f'{g:.2f}' for g in growth)),
        (f'speed-up vs numpy >= {TARGET_RATIO_VS_NUMPY:.0f}x', ratio >= TARGET_RATIO_VS_NUMPY,
         f'{ratio:.1f}x'),
        (f'cached start < {TARGET_CACHED_START_S:.0f} s', cached_start_s < TARGET_CACHED_START_S,
         f'{cached_start_s:.3f} s'),
        ('cold start really compiled, cached start really cached', cold_ok and cached_ok,
         f'cold misses={cold["cache_misses"]}, cached hits='
         f'{",".join(str(r["cache_hits"]) for r in cached_runs)}'),
    ]
    for name, ok, value in checks:
        print(f'CHECK {mark(ok)} {name} ({value})')
    print(f'RESULT steps_per_s_N20={steps_per_s:.0f} ratio_vs_numpy={ratio:.1f} '
          f'cold_compile_s={cold_compile_s:.3f} cached_start_s={cached_start_s:.3f}')


if __name__ == '__main__':
    main()
