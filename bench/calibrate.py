"""Benchmark of the twin of an arm (issue 20): ``timo calibrate`` on a hidden arm, then the
shadow twin on the calibrated model, on healthy runs and on runs with a fault.

The "real arm" is ``src/timo_bringup/config/truth_arm.yaml`` (the twin with hidden plant
parameters, 2 ms actuator lags, noise on every channel, three biases, two quantised channels).
The script writes its 19 s run as a bag (``write_run_bag`` of the compiled loop: the bag the
ROS graph records, bit for bit; tests/test_calibration.py records one over ROS) and a holdout
run (noise seed 2, θd = 0.9 rad), then:

1. **calibrate**: times the whole of ``timo calibrate BAG --holdout H --params <the seven
   physical parameters and a bias per channel> --out DIR`` in this process (reading both
   bags, the fit, the intervals, the holdout replays, writing calibrated.yaml,
   calibration.json, report.md and the figures), with the wall and CPU seconds, the load
   average before and after, and the breakdown; the seven alone beside it.
2. **shadow**: ``timo shadow BAG --calibration DIR`` (``shadow_bag(bag, calibration=DIR)``:
   the model ``DIR/calibrated.yaml``, the noise ``DIR/calibration.json``'s ``noise_sigma``;
   default shadow settings) on bags of the same arm, with bench/shadow.py's
   :func:`healthy_runs` and :func:`event_runs`:

   * healthy: noise seeds 101-110, 60 s each: every alarm is a false alarm;
   * payload: seeds 201-210, 12 s, tip_mass + 1 kg and tip_inertia + 0.05 kg m² at 10 s
     (a realism event);
   * sensor bias step: seeds 301-310, 12 s, the tip deflection sensor's bias + 2⁻¹² m
     (0.24 mm, 2.4 σ of its noise, four quantisation steps) from 10 s on.  The realism events
     change plant parameters only; the step is added to the recorded ``tip_deflection``,
     which is exactly the run of an arm whose bias stepped (the laws (11)-(13) never read
     ω(l), so the loop is unchanged, and a whole number of quantisation steps commutes with
     the rounding): checked bit for bit against such an arm on the first seed.

   The delay is first alarm − 10 s; an alarm before 10 s is a false alarm, none within 0.5 s
   a miss.  The rate is rows per wall second of ``shadow_bag`` on the 60 s bags, reading the
   bag included (median of ten), as in bench/shadow.py.

The last line is

    RESULT calibrate_s=<wall s> max_rel_error_well=<x> ci_coverage=<k/7>
    command_only_max_z=<z> shadow_cycles_per_s=<n> detection_delay_s=<s> false_alarms=<n>

(one line): ``max_rel_error_well`` the largest |estimate/truth − 1| over the seven physical
parameters marked "well", ``ci_coverage`` how many of the seven 95 % intervals hold the truth
on the 19 s run, ``command_only_max_z`` the largest |estimate − truth| / (95 % half-width /
1.96) over the seven of the command-only arm (``truth_arm_command.yaml``: no actuator model,
its bag boundary_state, command and clock; ~2 for honest intervals), ``detection_delay_s``
the worst delay over the payload and bias-step runs,
``false_alarms`` every alarm on the healthy runs and before the event on the others.  Targets:
calibrate_s ≤ 60 on 2 cores, max_rel_error_well ≤ 0.02, ci_coverage 7/7,
shadow_cycles_per_s ≥ 4000 (2× real time), detection_delay_s ≤ 0.5, false_alarms 0.  A miss
prints MISS; the exit status stays 0 (a measurement, not a test).

``--coverage N`` also fits N more runs of the arm (5 s, noise seeds 101..; ``--coverage-duration``,
``--coverage-seed`` change them; in memory) and prints
per parameter how often its interval held the truth (about 95 % for honest intervals), the
mean and spread of its standardised error z = (ln estimate − ln truth)/sd (0 and 1 for
unbiased, honest intervals), how often all seven held at once, and the chance of that which
the observed z imply.  ``--profile`` also computes the profile-likelihood interval of each of
the seven on the 19 s run (the code computes it for "weak" parameters only; ~2 min).
``--no-shadow`` skips part 2.

Run from the repo: ``.venv/bin/python bench/calibrate.py [--coverage 100] [--profile]`` (or
``make bench``).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TRUTH_ARM = REPO / 'src' / 'timo_bringup' / 'config' / 'truth_arm.yaml'
#: The arm as most arms give their data (issue 24): no actuator model, so a bag of
#: boundary_state, command and clock; noise on five channels, a bias, a quantised hub angle.
COMMAND_ARM = REPO / 'src' / 'timo_bringup' / 'config' / 'truth_arm_command.yaml'
EVENT_T = 10.0
HEALTHY_SEEDS = range(101, 111)
PAYLOAD_SEEDS = range(201, 211)
BIAS_SEEDS = range(301, 311)
#: The bias step on the tip deflection: four of the arm's quantisation steps (2⁻¹⁴ m).
BIAS_STEP = 2.0 ** -12


def _shadow_bench():
    """bench/shadow.py as a module (its healthy_runs and event_runs)."""
    spec = importlib.util.spec_from_file_location('bench_shadow',
                                                  Path(__file__).with_name('shadow.py'))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module            # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _load() -> str:
    return ' '.join(f'{x:.2f}' for x in os.getloadavg())


def _truth() -> dict:
    import yaml
    return yaml.safe_load(TRUTH_ARM.read_text())['/**/timo_plant']['ros__parameters']


def _standardised(estimate: float, ci95, truth: float, quantile: float) -> float:
    """z = (ln estimate − ln truth)/sd of a log-fitted parameter, sd from its 95 % interval
    (x ± quantile·sd in ln p)."""
    sd = (math.log(ci95[1]) - math.log(ci95[0])) / (2.0 * quantile)
    return (math.log(estimate) - math.log(truth)) / sd


def joint_chance(correlation, quantile: float = 1.959964, draws: int = 400_000) -> float:
    """P(all |z_i| <= quantile) for z ~ N(0, correlation): how often a set of honest 95 %
    intervals with these correlations holds the truth all at once (Monte Carlo, seeded)."""
    import numpy as np

    rng = np.random.default_rng(0)
    chol = np.linalg.cholesky(np.asarray(correlation) + 1e-12 * np.eye(len(correlation)))
    z = rng.standard_normal((draws, len(correlation))) @ chol.T
    return float(np.mean(np.all(np.abs(z) <= quantile, axis=1)))


def _coverage(count: int, keys: tuple[str, ...], duration: float = 5.0, first: int = 101
              ) -> None:
    """``--coverage``: N runs of ``duration`` s, noise seeds from ``first`` (module
    docstring)."""
    import numpy as np
    from scipy.special import stdtrit

    from timo_offline import calibration as cal
    from timo_offline.batch_loop import run_compiled
    from timo_offline.scenario import load_scenario

    truth = _truth()
    z = np.empty((count, len(cal.PHYSICAL_KEYS)))
    chances, errors = [], []
    began = time.perf_counter()
    for row, seed in enumerate(range(first, first + count)):
        record = run_compiled(load_scenario(TRUTH_ARM, (f'timo_plant.duration={duration!r}',
                                                        f'timo_plant.noise_seed={seed}')))
        inputs = np.column_stack([record['u_applied'], record['gamma1_applied'],
                                  record['gamma2_applied']])
        recording = cal.Recording(f'seed {seed}', record['measurement'], inputs,
                                  (False, False, False), 'applied_command', 0.0005)
        result = cal.calibrate([recording], load_scenario(), keys)
        quantile = float(stdtrit(result.residual_count - len(keys), 0.975))
        for i, k in enumerate(cal.PHYSICAL_KEYS):
            p = result.parameters[k]
            z[row, i] = _standardised(p.estimate, p.ci95, truth[k], quantile)
            errors.append(abs(p.estimate / truth[k] - 1.0))
        index = [result.correlation_keys.index(k) for k in cal.PHYSICAL_KEYS]
        chances.append(joint_chance(result.correlation[np.ix_(index, index)], quantile,
                                    50_000))
        inside = int(np.sum(np.abs(z[row]) <= quantile))
        print(f'  noise seed {seed}: {inside}/7 intervals hold the truth, z '
              + ' '.join(f'{v:+.2f}' for v in z[row])
              + f', max error {max(errors[-7:]):.2e} ({result.seconds:.1f} s)', flush=True)
    inside = np.abs(z) <= 1.959964
    se = 1.0 / math.sqrt(count)
    print(f'COVERAGE runs={count} ({duration:g} s each, seeds {first}-{first + count - 1}, '
          f'{time.perf_counter() - began:.0f} s): per '
          'parameter, intervals holding the truth; z = (ln estimate − ln truth)/sd: mean '
          '(its standard error ~' f'{se:.2f}) and standard deviation (1 for honest intervals)')
    for i, k in enumerate(cal.PHYSICAL_KEYS):
        print(f'  {k:18s} {int(inside[:, i].sum())}/{count}  mean z {z[:, i].mean():+.3f}  '
              f'sd z {z[:, i].std(ddof=1):.3f}  largest |z| {np.abs(z[:, i]).max():.2f}')
    print(f'  all intervals: {int(inside.sum())}/{inside.size} '
          f'({100 * inside.mean():.1f} %), sd of every z {z.std(ddof=1):.3f}, mean of each '
          f'run\'s mean z {z.mean():+.3f} ± {z.mean(axis=1).std(ddof=1) * se:.3f}; all seven at '
          f'once in {int(inside.all(axis=1).sum())}/{count} runs, where the runs\' own '
          f'correlations give {np.mean(chances):.2f} for honest intervals (0.95⁷ = 0.70 if '
          f'independent); max error {max(errors):.2e}')


def _command_only(root: Path, keys: tuple[str, ...]) -> float:
    """The command-only arm (:data:`COMMAND_ARM`), its 19 s run as a bag of boundary_state,
    command and clock, calibrated like the other (the seven and a bias per channel); prints
    each of the seven's z = (ln estimate − ln truth)/sd (sd: the 95 % half-width / 1.96) and
    the fit's verdict; returns the largest |z| (~2 expected for honest intervals)."""
    import yaml

    from timo_analysis.analysis import write_run_bag
    from timo_cli.cli import main as timo
    from timo_offline import calibration as cal
    from timo_offline.batch_loop import run_compiled
    from timo_offline.scenario import load_scenario

    truth = yaml.safe_load(COMMAND_ARM.read_text())['/**/timo_plant']['ros__parameters']
    bag = write_run_bag(root / 'command_arm', run_compiled(load_scenario(COMMAND_ARM)),
                        topics=('boundary_state', 'command', 'clock'))
    began = time.perf_counter()
    code = timo(['calibrate', str(bag), '--out', str(root / 'command_out'), '--params',
                 ','.join(keys), '--quiet', '--no-plots'])
    document = json.loads((root / 'command_out' / 'calibration.json').read_text())
    print(f'command-only arm (19 s, {COMMAND_ARM.name}): timo calibrate exit {code}, fit '
          f'{document.get("fit", "?")}, {time.perf_counter() - began:.1f} s; inputs '
          f'{document["inputs"][0]["topic"]} held {document["inputs"][0]["held"]}', flush=True)
    worst = 0.0
    for key in cal.PHYSICAL_KEYS:
        entry = document['parameters'][f'timo_plant.{key}']
        z = _standardised(entry['estimate'], entry['ci95'], truth[key], 1.959964)
        worst = max(worst, abs(z))
        print(f'  {key:18s} truth {truth[key]:<10g} estimate {entry["estimate"]:.9g} '
              f'(z {z:+.2f}) 95 % [{entry["ci95"][0]:.9g}, {entry["ci95"][1]:.9g}] '
              f'{entry["constrained"]}')
    biases = []
    for key in cal.BIAS_KEYS:
        entry = document['parameters'][f'timo_plant.{key}']
        sd = (entry['ci95'][1] - entry['ci95'][0]) / 2.0 / 1.959964
        error = entry['estimate'] - float(truth.get(key, 0.0))
        biases.append(f'{key[5:]} {error / sd:+.2f}' if sd > 0 else f'{key[5:]} exact')
    print('  the biases\' z (the noisy channels\' ~N(0, 1): their estimates are the mean of '
          'the noise): ' + ', '.join(biases))
    print('  the seven are pinned by the five exact channels (their residuals are float64 '
          'rounding, below the 1e-9-of-spread floor their intervals rest on): |z| << 1 there '
          'means conservative intervals, not luck', flush=True)
    return worst


def _shadow(root: Path, calibration: Path) -> dict:
    """Part 2 (module docstring): the shadow on the calibration, on healthy and faulty runs
    of the arm."""
    import numpy as np

    from timo_msgs_py import layout
    from timo_offline.batch_loop import run_compiled
    from timo_sim_node.core import shadow

    bench = _shadow_bench()
    arm = bench.arm_of(TRUTH_ARM)
    model = {'calibration': calibration}
    began = time.perf_counter()
    shadow.warm_up()
    print(f'shadow: --calibration {calibration.name} (calibrated.yaml and calibration.json); '
          f'warm-up {time.perf_counter() - began:.2f} s', flush=True)
    healthy = bench.healthy_runs(arm, HEALTHY_SEEDS, root, model)
    truth = arm(1.0, 1).plant
    payload = (f't={EVENT_T} tip_mass={truth.tip_mass + 1.0!r} '
               f'tip_inertia={truth.tip_inertia + 0.05!r}')
    detections = [bench.event_runs(arm, PAYLOAD_SEEDS, root, model, 'payload', EVENT_T,
                                   (f'timo_plant.events={payload}',))]
    # the bias step, and the check that it is the run of an arm whose bias stepped
    first = BIAS_SEEDS[0]
    base, stepped = (run_compiled(arm(12.0, first, *extra)) for extra in (
        (), (f'timo_plant.bias_tip_deflection={_truth()["bias_tip_deflection"] + BIAS_STEP!r}',)))
    row = int(np.searchsorted(base['t'], EVENT_T))

    def step(record) -> None:
        record['measurement'][row:, layout.TIP_DEFLECTION] += BIAS_STEP

    step(base)
    exact = (np.array_equal(base['measurement'][row:], stepped['measurement'][row:])
             and np.array_equal(base['u_applied'], stepped['u_applied']))
    print(f'bias step: the recorded tip_deflection + {BIAS_STEP:g} m from t = {EVENT_T:g} s is '
          f'the run of the arm with that bias (seed {first}): '
          + ('bit for bit' if exact else 'DIFFERS'), flush=True)
    detections.append(bench.event_runs(arm, BIAS_SEEDS, root, model, 'bias_step', EVENT_T,
                                       change=step))
    print(f'shadow rate: median {healthy.rate:,.0f} rows/s through timo shadow '
          f'(x{healthy.rate * 5e-4:.1f} real time), rows alone '
          f'{statistics.median(healthy.core_rates):,.0f}/s; largest healthy CUSUM '
          f'{max(healthy.peaks):.1f} against WARN {healthy.warn:g}')
    for d in detections:
        print(d.line())
    return {'rate': healthy.rate,
            'delay': max(d.worst for d in detections),
            'false_alarms': healthy.false_alarms + sum(d.early_alarms for d in detections),
            'exact_step': exact}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--coverage', type=int, default=0, metavar='N',
                        help='also fit N more runs (noise seeds) for the intervals\' coverage')
    parser.add_argument('--coverage-duration', type=float, default=5.0, metavar='S',
                        help='length of the --coverage runs (default 5 s; the bag is 19 s)')
    parser.add_argument('--coverage-seed', type=int, default=101, metavar='K',
                        help='noise seed of the first --coverage run (default 101)')
    parser.add_argument('--profile', action='store_true',
                        help='also the profile-likelihood interval of each of the seven')
    parser.add_argument('--no-shadow', action='store_true', help='calibration only')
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
        print(f'timo calibrate: {wall:.1f} s wall, {cpu:.1f} s CPU (load average {load_before} '
              f'before, {_load()} after); the fit {document["seconds"]:.1f} s, '
              f'{document["replays"]} replays; the rest reading the bags and writing the '
              'outputs', flush=True)
        # the seven alone (the biases left out: an unmodelled bias shows in the intervals)
        seven_wall = time.perf_counter()
        timo(['calibrate', str(bag), '--out', str(tmp / 'seven'), '--quiet', '--no-plots'])
        seven_wall = time.perf_counter() - seven_wall
        seven = json.loads((tmp / 'seven' / 'calibration.json').read_text())
        accuracy = _accuracy(document, seven, seven_wall, len(keys))
        if args.profile:
            _profiled(bag, keys)
        command_only_z = _command_only(tmp, keys)
        figures = None if args.no_shadow else _shadow(tmp, tmp / 'out')
    max_error, covered, ratios = accuracy
    checks = [('calibrate_s <= 60', wall <= 60.0),
              ('max_rel_error_well <= 0.02', max_error <= 0.02),
              ('ci_coverage 7/7', covered == 7),
              ('holdout RMSE <= 1.2 sigma', max(ratios) <= 1.2),
              ('command_only_max_z <= 3.92 (2x the 95 % half-width)', command_only_z <= 3.92)]
    if figures is not None:
        checks += [('shadow_cycles_per_s >= 4000', figures['rate'] >= 4000),
                   ('detection_delay_s <= 0.5', figures['delay'] <= 0.5),
                   ('false_alarms == 0', figures['false_alarms'] == 0)]
    for name, ok in checks:
        print(f'{"PASS" if ok else "MISS"} {name}')
    if args.coverage:
        _coverage(args.coverage, keys, args.coverage_duration, args.coverage_seed)
    line = (f'RESULT calibrate_s={wall:.1f} max_rel_error_well={max_error:.2e} '
            f'ci_coverage={covered}/7 command_only_max_z={command_only_z:.2f}')
    if figures is not None:
        line += (f' shadow_cycles_per_s={figures["rate"]:.0f} '
                 f'detection_delay_s={figures["delay"]:.4f} '
                 f'false_alarms={figures["false_alarms"]}')
    print(line, flush=True)
    return 0


def _accuracy(document: dict, seven: dict, seven_wall: float, fitted: int
              ) -> tuple[float, int, list[float]]:
    """Print the calibration's stages, estimates (with z) and intervals against the truth,
    the chance that honest intervals with its correlations hold all seven, the holdout and
    the modes, and the seven alone; (max error of a well one, intervals holding, holdout
    RMSE / σ per channel)."""
    from scipy.special import stdtrit

    from timo_offline import calibration as cal

    truth = _truth()
    errors, covered = [], 0
    for stage in document['stages']:
        print(f'  {stage["name"]}: window {stage["window_s"]:g} s, {stage["replays"]} replays, '
              f'{stage["seconds"]:.2f} s')
    quantile = float(stdtrit(document['residuals'] - fitted, 0.975))  # Student's t
    for key in cal.PHYSICAL_KEYS:
        entry = document['parameters'][f'timo_plant.{key}']
        error = entry['estimate'] / truth[key] - 1.0
        inside = entry['ci95'][0] <= truth[key] <= entry['ci95'][1]
        covered += inside
        if entry['constrained'] == 'well':
            errors.append(abs(error))
        z = _standardised(entry['estimate'], entry['ci95'], truth[key], quantile)
        print(f'  {key:18s} truth {truth[key]:<10g} estimate {entry["estimate"]:.7g} '
              f'({error:+.2e}, z {z:+.2f}) 95 % [{entry["ci95"][0]:.7g}, '
              f'{entry["ci95"][1]:.7g}] {"holds" if inside else "MISSES"} the truth, '
              f'{entry["constrained"]}')
    matrix = document['correlation']['matrix']
    index = [document['correlation']['keys'].index(f'timo_plant.{k}') for k in cal.PHYSICAL_KEYS]
    chance = joint_chance([[matrix[i][j] for j in index] for i in index], quantile)
    print(f'  honest 95 % intervals with this run\'s correlations hold all seven at once with '
          f'probability {chance:.2f} (0.95⁷ = 0.70 if independent)')
    ratios = [document['holdout_rmse']['after'][c] / truth[f'noise_{c}']
              for c in document['noise_sigma']]
    print(f'  holdout RMSE / the arm\'s noise σ: {min(ratios):.3f} to {max(ratios):.3f} '
          '(target <= 1.2)')
    prior, fitted_modes = (document['natural_frequencies'][k][:3] for k in ('prior', 'fitted'))
    print(f'  first modes (Hz): prior {[round(f, 6) for f in prior]}, fitted '
          f'{[round(f, 6) for f in fitted_modes]}')
    seven_errors = [abs(seven['parameters'][f'timo_plant.{k}']['estimate'] / truth[k] - 1.0)
                    for k in cal.PHYSICAL_KEYS]
    seven_covered = sum(seven['parameters'][f'timo_plant.{k}']['ci95'][0] <= truth[k]
                        <= seven['parameters'][f'timo_plant.{k}']['ci95'][1]
                        for k in cal.PHYSICAL_KEYS)
    print(f'the seven physical parameters alone (no bias keys, no plots): {seven_wall:.1f} s '
          f'wall, max error {max(seven_errors):.2e}, {seven_covered}/7 intervals hold the '
          'truth (the arm\'s biases unmodelled)', flush=True)
    return (max(errors) if errors else float('nan')), covered, ratios


def _profiled(bag: Path, keys: tuple[str, ...]) -> None:
    """``--profile``: the 19 s bag calibrated again in memory with the profile-likelihood
    interval of each of the seven, printed beside the Jacobian's."""
    from timo_offline import calibration as cal
    from timo_offline.scenario import load_scenario

    truth = _truth()
    began = time.perf_counter()
    scenario = load_scenario()
    result = cal.calibrate([cal.load_recording(bag, scenario)], scenario, keys,
                           profile=cal.PHYSICAL_KEYS)
    print(f'profile-likelihood intervals of the seven ({time.perf_counter() - began:.0f} s):')
    for k in cal.PHYSICAL_KEYS:
        p = result.parameters[k]
        (lo, hi), (jlo, jhi) = p.profile_ci95, p.ci95
        print(f'  {k:18s} profile [{lo:.8g}, {hi:.8g}] '
              f'{"holds" if lo <= truth[k] <= hi else "MISSES"} the truth; its half-widths '
              f'{(p.estimate - lo) / (p.estimate - jlo):.4f} and '
              f'{(hi - p.estimate) / (jhi - p.estimate):.4f} of the Jacobian\'s', flush=True)


if __name__ == '__main__':
    sys.exit(main())
