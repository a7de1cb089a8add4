"""Benchmark of ``timo calibrate`` on the truth arm (issue 20, parts 1-2).

The "real arm" is ``src/timo_bringup/config/truth_arm.yaml`` (the twin with hidden plant
parameters, 2 ms actuator lags, noise on every channel, three biases, two quantised channels).
The script writes its 19 s run as a bag (``write_run_bag`` of the compiled loop: the bag the
ROS graph records, bit for bit; tests/test_calibration.py records one over ROS) and a holdout
run (noise seed 2, θd = 0.9 rad), then times the whole of ``timo calibrate BAG --holdout H
--params <the seven physical parameters and a bias per channel> --out DIR`` in this process:
reading both bags, the fit, the intervals, the holdout replays, writing calibrated.yaml,
calibration.json, report.md and the figures.  It prints the wall and CPU seconds, the load
average before and after, and the breakdown.

The last line is

    RESULT calibrate_s=<wall s> max_rel_error_well=<x> ci_coverage=<k/7>

(one line): ``max_rel_error_well`` the largest |estimate/truth − 1| over the seven physical
parameters marked "well", ``ci_coverage`` how many of the seven 95 % intervals hold the truth.
Targets: calibrate_s ≤ 60 on 2 cores, max_rel_error_well ≤ 0.02, ci_coverage 7/7.  A miss
prints MISS; the exit status stays 0 (a measurement, not a test).

``--coverage N`` also fits N more runs of the arm (5 s, noise seeds 101.., in memory) and prints
per parameter how often its interval held the truth (about 95 % for honest intervals) and how
often all seven did at once (about 0.95⁷ ≈ 70 % if they were independent).

Run from the repo: ``.venv/bin/python bench/calibrate.py [--coverage 20]`` (or ``make bench``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TRUTH_ARM = REPO / 'src' / 'timo_bringup' / 'config' / 'truth_arm.yaml'


def _load() -> str:
    return ' '.join(f'{x:.2f}' for x in os.getloadavg())


def _truth() -> dict:
    import yaml
    return yaml.safe_load(TRUTH_ARM.read_text())['/**/timo_plant']['ros__parameters']


def _coverage(count: int, keys: tuple[str, ...]) -> None:
    import numpy as np

    from timo_offline import calibration as cal
    from timo_offline.batch_loop import run_compiled
    from timo_offline.scenario import load_scenario

    truth = _truth()
    covered = {k: 0 for k in cal.PHYSICAL_KEYS}
    all_seven = 0
    errors = []
    began = time.perf_counter()
    for seed in range(101, 101 + count):
        record = run_compiled(load_scenario(TRUTH_ARM, ('timo_plant.duration=5.0',
                                                        f'timo_plant.noise_seed={seed}')))
        inputs = np.column_stack([record['u_applied'], record['gamma1_applied'],
                                  record['gamma2_applied']])
        recording = cal.Recording(f'seed {seed}', record['measurement'], inputs,
                                  (False, False, False), 'applied_command', 0.0005)
        result = cal.calibrate([recording], load_scenario(), keys)
        inside = 0
        for k in cal.PHYSICAL_KEYS:
            p = result.parameters[k]
            ok = p.ci95[0] <= truth[k] <= p.ci95[1]
            covered[k] += ok
            inside += ok
            errors.append(abs(p.estimate / truth[k] - 1.0))
        all_seven += inside == 7
        print(f'  noise seed {seed}: {inside}/7 intervals hold the truth, max error '
              f'{max(errors[-7:]):.2e} ({result.seconds:.1f} s)', flush=True)
    print(f'COVERAGE runs={count} (5 s each, {time.perf_counter() - began:.0f} s) '
          + ' '.join(f'{k}={covered[k]}/{count}' for k in cal.PHYSICAL_KEYS)
          + f' all_seven={all_seven}/{count} max_rel_error={max(errors):.2e}')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--coverage', type=int, default=0, metavar='N',
                        help='also fit N more runs (noise seeds) for the intervals\' coverage')
    args = parser.parse_args()

    from timo_analysis.analysis import write_run_bag
    from timo_cli.cli import main as timo
    from timo_offline import calibration as cal
    from timo_offline.batch_loop import run_compiled, warm_up
    from timo_offline.scenario import load_scenario

    keys = cal.PHYSICAL_KEYS + cal.BIAS_KEYS
    print(f'bench/calibrate.py: {os.cpu_count()} CPUs, load average {_load()}', flush=True)
    print(f'warm-up (load or compile the compiled loop): {warm_up():.2f} s')
    with tempfile.TemporaryDirectory(prefix='timo-calibrate-bench-') as tmp:
        tmp = Path(tmp)
        began = time.perf_counter()
        bag = write_run_bag(tmp / 'arm', run_compiled(load_scenario(TRUTH_ARM)))
        holdout = write_run_bag(tmp / 'holdout', run_compiled(load_scenario(TRUTH_ARM, (
            'timo_plant.noise_seed=2', 'timo_controller.theta_desired=0.9'))))
        print(f'wrote the 19 s arm bag and its holdout in {time.perf_counter() - began:.1f} s')
        load_before = _load()
        wall, cpu = time.perf_counter(), time.process_time()
        code = timo(['calibrate', str(bag), '--holdout', str(holdout), '--out',
                     str(tmp / 'out'), '--params', ','.join(keys), '--quiet'])
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        if code != 0:
            print(f'timo calibrate failed with status {code}', file=sys.stderr)
            return 1
        document = json.loads((tmp / 'out' / 'calibration.json').read_text())
        # the seven alone (the biases left out: an unmodelled bias shows in the intervals)
        seven_wall = time.perf_counter()
        timo(['calibrate', str(bag), '--out', str(tmp / 'seven'), '--quiet', '--no-plots'])
        seven_wall = time.perf_counter() - seven_wall
        seven = json.loads((tmp / 'seven' / 'calibration.json').read_text())
    truth = _truth()
    errors, covered = [], 0
    print(f'timo calibrate: {wall:.1f} s wall, {cpu:.1f} s CPU (load average {load_before} '
          f'before, {_load()} after); the fit {document["seconds"]:.1f} s, '
          f'{document["replays"]} replays; the rest reading the bags and writing the outputs')
    for stage in document['stages']:
        print(f'  {stage["name"]}: window {stage["window_s"]:g} s, {stage["replays"]} replays, '
              f'{stage["seconds"]:.2f} s')
    for key in cal.PHYSICAL_KEYS:
        entry = document['parameters'][f'timo_plant.{key}']
        error = entry['estimate'] / truth[key] - 1.0
        inside = entry['ci95'][0] <= truth[key] <= entry['ci95'][1]
        covered += inside
        if entry['constrained'] == 'well':
            errors.append(abs(error))
        print(f'  {key:18s} truth {truth[key]:<10g} estimate {entry["estimate"]:.7g} '
              f'({error:+.2e}) 95 % [{entry["ci95"][0]:.7g}, {entry["ci95"][1]:.7g}] '
              f'{"holds" if inside else "MISSES"} the truth, {entry["constrained"]}')
    ratios = [document['holdout_rmse']['after'][c] / truth[f'noise_{c}']
              for c in document['noise_sigma']]
    print(f'  holdout RMSE / the arm\'s noise σ: {min(ratios):.3f} to {max(ratios):.3f} '
          '(target <= 1.2)')
    prior, fitted = (document['natural_frequencies'][k][:3] for k in ('prior', 'fitted'))
    print(f'  first modes (Hz): prior {prior}, fitted {[round(f, 6) for f in fitted]}')
    seven_errors = [abs(seven['parameters'][f'timo_plant.{k}']['estimate'] / truth[k] - 1.0)
                    for k in cal.PHYSICAL_KEYS]
    seven_covered = sum(seven['parameters'][f'timo_plant.{k}']['ci95'][0] <= truth[k]
                        <= seven['parameters'][f'timo_plant.{k}']['ci95'][1]
                        for k in cal.PHYSICAL_KEYS)
    print(f'the seven physical parameters alone (no bias keys, no plots): {seven_wall:.1f} s '
          f'wall, max error {max(seven_errors):.2e}, {seven_covered}/7 intervals hold the '
          'truth (the arm\'s biases unmodelled)')
    max_error = max(errors) if errors else float('nan')
    for name, ok in (('calibrate_s <= 60', wall <= 60.0),
                     ('max_rel_error_well <= 0.02', max_error <= 0.02),
                     ('ci_coverage 7/7', covered == 7),
                     ('holdout RMSE <= 1.2 sigma', max(ratios) <= 1.2)):
        print(f'{"PASS" if ok else "MISS"} {name}')
    if args.coverage:
        _coverage(args.coverage, keys)
    print(f'RESULT calibrate_s={wall:.1f} max_rel_error_well={max_error:.2e} '
          f'ci_coverage={covered}/7', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
