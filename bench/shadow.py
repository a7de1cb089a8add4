"""Benchmark of the shadow twin (issue 20, parts 3-4): its rate offline, how fast it flags a
payload, and whether it ever alarms on a healthy arm.

The arm is the twin itself, ``src/timo_bringup/config/shadow_arm.yaml`` (the paper's plant and
controller with noise on all ten measured channels, an 18-bit hub encoder, a tip-slope bias
and 2 ms actuator lags), run through the compiled loop (``timo_offline.batch_loop``) and
written as a bag (``timo_analysis.analysis.write_run_bag``, the topics a shadow reads).  The
shadow is ``timo shadow`` (``timo_analysis.shadow.shadow_bag``, default settings) with the
arm's own parameters as its model: the shadow's own study, its tolerance to a model a few
percent off beside it.  The pipeline issue 20 asks for (a hidden arm recorded, ``timo
calibrate``, then the shadow on ``calibrated.yaml`` and ``calibration.json``) is
``bench/calibrate.py``, which runs :func:`healthy_runs` and :func:`event_runs` of this file.

* **healthy**: seeds 101-110, 60 s each: every alarm is a false alarm; the largest CUSUM
  seen is printed beside the WARN level.
* **payload**: seeds 201-210, 12 s each, tip_mass 2 → 3 kg and tip_inertia 0.1 → 0.15 kg m²
  at t = 10 s: the delay is first alarm − 10 s (the worst of the seeds is reported); an alarm
  before the event counts as a false alarm, a seed without an alarm within 0.5 s as a miss.
* **rate**: control periods (bag rows) per wall second of ``shadow_bag`` on the 60 s bags
  (reading and checking the bag included, the one-off Riccati solution not), median of the
  ten; the rows alone (the compiled call) beside it.
* **stream** (not part of the RESULT): the cost of a row on the node's path (messages in,
  one row at a time, no DDS).
* **tolerance** (not part of the RESULT): models whose seven plant parameters are off by
  ±0.5, 1 and 2 % (random signs, three draws) on the healthy and payload runs of the first
  three seeds, from the arrays in memory: false alarms, the last one's time, detection delay.

``--figure DIR`` also writes ``shadow_payload.png`` there: the realism work's payload run
(tip_mass 2 → 3 kg, tip_inertia 0.1 → 0.15 kg m² at 10 s; 19 s) with the controller's M̂, Ĵ
and what the shadow sees (README "Shadow twin and fault detection").

The last line is

    RESULT shadow_cycles_per_s=<n> detection_delay_s=<s> false_alarms=<n>

Targets: shadow_cycles_per_s >= 4000 (2x real time at Tc = 0.5 ms), detection_delay_s <= 0.5,
false_alarms 0.  A miss is reported as MISS; the exit status stays 0 (a measurement).
Run from the repo: ``.venv/bin/python bench/shadow.py [--figure docs/figures]``.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
ARM = REPO / 'src' / 'timo_bringup' / 'config' / 'shadow_arm.yaml'
PAYLOAD_T = 10.0
PAYLOAD = f't={PAYLOAD_T} tip_mass=3.0 tip_inertia=0.15'
HEALTHY_SEEDS = range(101, 111)
PAYLOAD_SEEDS = range(201, 211)
PLANT_KEYS = ('mass_per_length', 'tip_mass', 'bending_stiffness', 'rotary_inertia',
              'tip_inertia', 'hub_inertia', 'shear_stiffness')
SHADOW_TOPICS = ('boundary_state', 'applied_command', 'command', 'events')
#: An arm: (duration s, noise seed, --set overrides...) -> Scenario.
Arm = Callable[..., object]


def arm_of(path: Path) -> Arm:
    """The arm of a scenario file, as ``arm(duration, seed, *overrides)``."""
    def arm(duration: float, seed: int, *extra: str):
        from timo_offline.scenario import load_scenario
        return load_scenario(path, (f'timo_plant.duration={duration!r}',
                                    f'timo_plant.noise_seed={seed}', *extra))
    return arm


arm = arm_of(ARM)


def inputs(record) -> np.ndarray:
    return np.column_stack([record['u_applied'], record['gamma1_applied'],
                            record['gamma2_applied']])


@dataclass
class Healthy:
    """What :func:`healthy_runs` measured: every alarm is a false one."""

    false_alarms: int = 0
    rates: list[float] = field(default_factory=list)       # rows/s of shadow_bag, read incl.
    core_rates: list[float] = field(default_factory=list)  # rows/s of the compiled rows alone
    peaks: list[float] = field(default_factory=list)       # largest CUSUM of each run
    warn: float = math.nan
    records: dict = field(default_factory=dict)            # the first three runs' arrays

    @property
    def rate(self) -> float:
        return statistics.median(self.rates)


@dataclass
class Detection:
    """What :func:`event_runs` measured: delays of the first alarm after the event."""

    name: str
    event_t: float
    seeds: int = 0
    delays: list[float] = field(default_factory=list)
    missed: int = 0
    early_alarms: int = 0                                  # before the event: false alarms
    channels: list[str] = field(default_factory=list)
    records: dict = field(default_factory=dict)

    @property
    def worst(self) -> float:
        return max(self.delays) if not self.missed else math.inf

    def line(self) -> str:
        median = statistics.median(self.delays) if self.delays else math.nan
        return (f'{self.name}: delay median {median:.4f} s, worst {self.worst:.4f} s, '
                f'{self.missed} of {self.seeds} missed, {self.early_alarms} alarms before '
                f't = {self.event_t:g} s; first channels {dict(Counter(self.channels))}')


def healthy_runs(arm: Arm, seeds, root: Path, model: dict, duration: float = 60.0
                 ) -> Healthy:
    """Healthy runs of ``arm`` (``duration`` s each, one noise seed each) written as bags and
    run through ``timo shadow`` (``shadow_bag``) with ``model`` (its ``scenario`` and
    ``calibration`` arguments)."""
    from timo_analysis.analysis import write_run_bag
    from timo_analysis.shadow import shadow_bag
    from timo_offline.batch_loop import run_compiled

    out = Healthy()
    for seed in seeds:
        record = run_compiled(arm(duration, seed))
        bag = write_run_bag(root / f'healthy_{seed}', record, topics=SHADOW_TOPICS)
        report = shadow_bag(bag, out=root / f'healthy_{seed}_shadow', plots=False, **model)
        run = report.run
        out.warn = run.model.settings.warn_threshold
        out.false_alarms += len(run.alarms)
        out.rates.append(report.rows_per_s)
        out.core_rates.append(run.t.size / report.seconds_run)
        out.peaks.append(float(np.nanmax(run.outputs.cusum)))
        if len(out.records) < 3:
            out.records[seed] = record
        print(f'healthy seed {seed}: {run.t.size} rows, {len(run.alarms)} alarms, largest '
              f'CUSUM {out.peaks[-1]:.1f} (WARN {out.warn:g}); {report.rows_per_s:,.0f} rows/s '
              f'(read {report.seconds_read:.2f} s, rows {report.seconds_run:.3f} s)',
              flush=True)
    return out


def event_runs(arm: Arm, seeds, root: Path, model: dict, name: str, event_t: float,
               overrides: tuple[str, ...] = (), change: Callable | None = None,
               duration: float = 12.0) -> Detection:
    """Runs of ``arm`` with an event at ``event_t`` (``overrides``, e.g. the realism
    ``events``; or ``change(record)``, which alters the recorded arrays in place), written as
    bags and run through ``timo shadow`` with ``model``: the delay of the first alarm after
    the event (none within 0.5 s: a miss), alarms before it (false alarms)."""
    from timo_analysis.analysis import write_run_bag
    from timo_analysis.shadow import shadow_bag
    from timo_offline.batch_loop import run_compiled

    out = Detection(name, event_t)
    for seed in seeds:
        record = run_compiled(arm(duration, seed, *overrides))
        if change is not None:
            change(record)
        bag = write_run_bag(root / f'{name}_{seed}', record, topics=SHADOW_TOPICS)
        run = shadow_bag(bag, out=root / f'{name}_{seed}_shadow', plots=False, **model).run
        early = [a for a in run.alarms if a.t < event_t]
        late = [a for a in run.alarms if a.t >= event_t]
        out.seeds += 1
        out.early_alarms += len(early)
        if late and late[0].t - event_t <= 0.5:
            out.delays.append(late[0].t - event_t)
            out.channels.append(late[0].channel)
        else:
            out.missed += 1
        if len(out.records) < 3:
            out.records[seed] = record
        first = late[0] if late else None
        print(f'{name} seed {seed}: {len(early)} alarms before t = {event_t:g} s; first '
              + (f'{first.channel} {first.level} at +{first.t - event_t:.4f} s'
                 if first else 'none'), flush=True)
    return out


def main() -> int:
    import yaml

    from timo_sim_node.core import shadow

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--figure', metavar='DIR', help='write shadow_payload.png there')
    parser.add_argument('--work', metavar='DIR', help='where the bags go (default: a new '
                        'temporary directory; about 60 MB)')
    args = parser.parse_args()
    print(f'bench/shadow.py: {os.cpu_count()} CPUs, load average '
          f'{" ".join(f"{x:.2f}" for x in os.getloadavg())}')
    if args.work:
        root = Path(args.work)
        root.mkdir(parents=True, exist_ok=True)
    else:
        root = Path(tempfile.mkdtemp(prefix='timo_shadow_bench_'))
    model_file = root / 'model.yaml'
    model_file.write_text(yaml.safe_dump(arm(60.0, 1).to_yaml_dict()))
    model = {'scenario': model_file}
    start = time.perf_counter()
    shadow.warm_up()
    print(f'warm-up (load or compile the shadow rows): {time.perf_counter() - start:.2f} s')

    healthy = healthy_runs(arm, HEALTHY_SEEDS, root, model)
    payload = event_runs(arm, PAYLOAD_SEEDS, root, model, 'payload', PAYLOAD_T,
                         (f'timo_plant.events={PAYLOAD}',))
    rate = healthy.rate
    delay = payload.worst
    false_alarms = healthy.false_alarms + payload.early_alarms
    print(f'rate: median {rate:,.0f} rows/s through timo shadow (x{rate * 5e-4:.1f} real time), '
          f'rows alone {statistics.median(healthy.core_rates):,.0f}/s; largest healthy CUSUM '
          f'{max(healthy.peaks):.1f} against WARN {healthy.warn:g}')
    print(f'{payload.line()}; false alarms {false_alarms} over {len(HEALTHY_SEEDS)} x 60 s '
          f'healthy and {len(PAYLOAD_SEEDS)} x {PAYLOAD_T:g} s before the payload')
    stream(healthy.records)
    tolerance(healthy.records, payload.records)
    if args.figure:
        print(f'wrote {figure(Path(args.figure))}')
    for name, ok in (('shadow_cycles_per_s >= 4000', rate >= 4000),
                     ('detection_delay_s <= 0.5', delay <= 0.5),
                     ('false_alarms == 0', false_alarms == 0)):
        print(f'{"PASS" if ok else "MISS"} {name}')
    print(f'RESULT shadow_cycles_per_s={rate:.0f} detection_delay_s={delay:.4f} '
          f'false_alarms={false_alarms}')
    return 0


def stream(healthy: dict) -> None:
    """The node's path without DDS: 20 s of a healthy run message by message through
    :class:`~timo_sim_node.core.shadow.ShadowStream` (measurement, command, applied input)."""
    from timo_sim_node.core import shadow

    record = next(iter(healthy.values()))
    s = arm(60.0, 1)
    model = shadow.build_model(s.plant, s.run, s.realism.sensor, shadow.ShadowSettings())
    rows = 40_000
    stamps = np.rint(record['t'][:rows] * 1e9).astype(np.int64).tolist()
    y = record['measurement'][:rows].tolist()
    a = inputs(record)[:rows].tolist()
    c = np.column_stack([record['u'], record['gamma1'], record['gamma2']])[:rows].tolist()
    feed = shadow.ShadowStream(model)
    start = time.perf_counter()
    for k, stamp in enumerate(stamps):
        feed.add_measurement(stamp, y[k])
        feed.poll()
        feed.add_input('command', stamp, c[k])
        feed.add_input('applied_command', stamp, a[k])
        feed.poll()
    seconds = time.perf_counter() - start
    print(f'stream (the node\'s rows without DDS): {feed.rows_run} rows in {seconds:.2f} s, '
          f'{1e6 * seconds / feed.rows_run:.1f} µs a row')


def tolerance(healthy: dict, payload: dict) -> None:
    """Models off by a few percent on the first runs (module docstring)."""
    from timo_sim_node.core import shadow

    truth = arm(60.0, 1)
    for error in (0.005, 0.01, 0.02):
        alarms, last, delays = 0, 0.0, []
        for draw in range(3):
            rng = np.random.default_rng(1000 + draw)
            signs = rng.choice([-1.0, 1.0], len(PLANT_KEYS)).tolist()
            changed = [f'timo_plant.{name}={getattr(truth.plant, name) * (1 + error * sign)!r}'
                       for name, sign in zip(PLANT_KEYS, signs, strict=True)]
            off = arm(60.0, 1, *changed)
            model = shadow.build_model(off.plant, off.run, off.realism.sensor,
                                       shadow.ShadowSettings())
            for record in healthy.values():
                run = shadow.run_shadow(model, np.rint(record['t'] * 1e9).astype(np.int64),
                                        record['measurement'], inputs(record),
                                        'applied_command')
                alarms += len(run.alarms)
                last = max([last] + [a.t for a in run.alarms])
            for record in payload.values():
                run = shadow.run_shadow(model, np.rint(record['t'] * 1e9).astype(np.int64),
                                        record['measurement'], inputs(record),
                                        'applied_command')
                after = [a.t - PAYLOAD_T for a in run.alarms if a.t >= PAYLOAD_T]
                alarms += len(run.alarms) - len(after)
                delays.append(after[0] if after else float('inf'))
        print(f'tolerance: parameters off by ±{100 * error:g} % (3 draws x 3 seeds): '
              f'{alarms} false alarms' + (f' (the last at t = {last:.2f} s)' if alarms else '')
              + f', payload delay worst {max(delays):.4f} s')


def figure(out: Path) -> Path:
    """The payload run of the realism work through the shadow (module docstring)."""
    from timo_analysis.report import _mark_events, _pyplot
    from timo_msgs_py import layout
    from timo_offline.batch_loop import run_compiled
    from timo_sim_node.core import shadow

    record = run_compiled(arm(19.0, 31, f'timo_plant.events={PAYLOAD}'))
    stamps = np.rint(record['t'] * 1e9).astype(np.int64)
    truth = arm(19.0, 31)
    after = arm(19.0, 31, 'timo_plant.tip_mass=3.0', 'timo_plant.tip_inertia=0.15')
    runs = {}
    for label, s in (('model M = 2 kg (the arm before)', truth),
                     ('model M = 3 kg (the arm after)', after)):
        model = shadow.build_model(s.plant, s.run, s.realism.sensor, shadow.ShadowSettings())
        runs[label] = shadow.run_shadow(model, stamps, record['measurement'], inputs(record),
                                        'applied_command')
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True)
    t = record['t']
    axes[0].plot(t, record['M_hat'], label='M̂ (kg)')
    axes[0].plot(t, record['J_hat'], label='Ĵ (kg m²)')
    axes[0].plot([t[0], PAYLOAD_T, PAYLOAD_T, t[-1]], [2.0, 2.0, 3.0, 3.0], color='0.4',
                 linestyle=':', linewidth=1.0, label='M of the arm (kg)')
    axes[0].set_ylabel('controller estimates')
    width = 400                                               # 0.2 s windows
    channels = (layout.TIP_DEFLECTION_RATE, layout.HUB_ANGLE_RATE)
    for (label, run), style in zip(runs.items(), ('-', '--'), strict=True):
        for channel, color in zip(channels, ('C0', 'C1'), strict=True):
            z2 = np.nan_to_num(run.outputs.normalised[:, channel] ** 2)
            power = np.convolve(z2, np.ones(width) / width, mode='same')
            axes[1].plot(t, np.sqrt(power), style, color=color, linewidth=0.9,
                         label=f'{shadow.CHANNELS[channel]}, {label}')
        levels = run.outputs.levels.max(axis=1)
        axes[2].step(t, levels, style, where='post', label=label)
    axes[1].axhline(1.0, color='k', linewidth=0.7)
    axes[1].set_yscale('log')
    axes[1].set_ylabel('RMS of z over 0.2 s\n(1 = the band)')
    axes[2].set_yticks([0, 1, 2], ['OK', 'WARN', 'ERROR'])
    axes[2].set_ylabel('shadow level')
    events = [(PAYLOAD_T, 'tip_mass 2→3, tip_inertia 0.1→0.15')]
    for ax in axes:
        ax.grid(True, alpha=0.3)
        _mark_events(ax, events)
        ax.legend(fontsize=7, loc='upper left')
    axes[0].set_title('Payload at 10 s: the controller\'s estimates and what the shadow sees')
    axes[-1].set_xlabel('t (s)')
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / 'shadow_payload.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    for label, run in runs.items():
        z = run.outputs.normalised
        rms = {name: float(np.sqrt(np.nanmean(z[(run.t > lo) & (run.t < hi),
                                                 layout.TIP_DEFLECTION_RATE] ** 2)))
               for name, lo, hi in (('4-10 s', 4.0, 10.0), ('10-14 s', 10.0, 14.0),
                                    ('14-19 s', 14.0, 19.0))}
        print(f'figure, {label}: first alarm {run.first_alarm_t}; RMS z of '
              f'tip_deflection_rate ' + ', '.join(f'{k} {v:.2f}' for k, v in rms.items()))
    m = record['M_hat']
    print(f'figure: M̂ at 10 s {m[t.searchsorted(10.0)]:.3f} kg, at 19 s {m[-1]:.3f} kg; Ĵ '
          f'{record["J_hat"][t.searchsorted(10.0)]:.3f} -> {record["J_hat"][-1]:.3f} kg m²')
    return path


if __name__ == '__main__':
    raise SystemExit(main())
