"""``timo shadow``: the shadow twin run offline on a recorded run, for CI regression of an
arm's data.

:func:`shadow_bag` reads a bag's ``boundary_state`` and the inputs the arm applied
(``applied_command`` when the bag has it, else ``command``; ``events`` to mark them), runs
the rows through :func:`timo_sim_node.core.shadow.run_shadow` (the compiled rows the plant
node runs in ``mode: shadow``, a whole stretch of the recording per call) with the model of a
scenario file (``calibrated.yaml``, or the arm's own parameters) and the noise of a
``calibration.json``, and writes into the output directory:

- ``shadow.json``: ``{"first_alarm_t": s or null, "alarms": [{"t": s, "level": "WARN" |
  "ERROR", "channel": name}], "residual_rms": {channel: RMS of measured − predicted over the
  tested rows, in the channel's unit}}``, then what produced them (rows, the stretches run,
  the input source and hold, the noise and innovation σ per channel, the test's constants);
  the hold (``shadow_input_hold`` 'auto') is the rule every replay reads
  (:func:`recorded_hold`: commands zero order, applied inputs zero order where the bag's
  commands explain them or the plant announced them held, first order otherwise), per
  input: ``input_hold`` 'zero_order' | 'first_order' | 'per_input', ``input_hold_per_input``
  and ``input_hold_reasons``;
- ``residuals.png``: per channel, measured − predicted with the band ±3 √S_ii (left) and the
  CUSUM against its WARN and ERROR levels (right), the events and the alarms marked.
"""
from __future__ import annotations

import dataclasses
import json
import time
import types
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from timo_msgs_py import layout
from timo_msgs_py import topics as twin_topics
from timo_recorder.bag_reader import BagError

#: What a shadow run reads of a bag (relative names).
SHADOW_TOPICS = (twin_topics.BOUNDARY_STATE, twin_topics.APPLIED_COMMAND, twin_topics.COMMAND,
                 twin_topics.EVENTS)


class ShadowError(ValueError):
    """A model or settings the shadow cannot run (exit status 2, one line)."""

    exit_code = 2


@dataclass
class ShadowReport:
    """What :func:`shadow_bag` did: the run, the files it wrote and how long it took."""

    run: object                                  # timo_sim_node.core.shadow.ShadowRun
    out: Path
    summary: dict
    files: list[Path]
    seconds_read: float
    seconds_run: float

    @property
    def rows_per_s(self) -> float:
        """Rows (control periods) per wall second, reading the bag included."""
        return self.run.t.size / max(self.seconds_read + self.seconds_run, 1e-9)


def shadow_inputs(arrays: dict, source: str) -> np.ndarray:
    """(R, 3) inputs (u, γ1, γ2) of a run's arrays: the applied ones or the commands."""
    prefix = ('u_applied', 'gamma1_applied', 'gamma2_applied') if source == 'applied_command' \
        else ('u', 'gamma1', 'gamma2')
    return np.column_stack([np.asarray(arrays[name], dtype=np.float64) for name in prefix])


def recorded_hold(run, arrays: dict, source: str, inputs: np.ndarray):
    """How the bag's inputs were held (:func:`timo_sim_node.core.input_hold.input_hold`):
    commands held; applied inputs held where the bag's commands explain every value, else
    as the plant announced in the bag's metadata (``run.inputs_announced``), else sampled."""
    from timo_sim_node.core import input_hold

    if source == input_hold.COMMAND:
        return input_hold.input_hold(source)
    command = None
    if len(run.joint_states.get(twin_topics.COMMAND, ())):
        command = shadow_inputs(arrays, input_hold.COMMAND)
    announced = run.inputs_announced
    held = None if announced is None else [h == twin_topics.HOLD_HELD
                                           for h in announced['hold']]
    return input_hold.input_hold(source, inputs, command, held)


def shadow_bag(bag: str | Path, scenario: str | Path | None = None,
               out: str | Path | None = None, calibration: str | Path | None = None,
               overrides: Sequence[str] = (), namespace: str | None = None,
               plots: bool = True, accept_misfit: bool = False) -> ShadowReport:
    """Run the shadow over a bag and write ``shadow.json`` and the plots (module docstring).

    :param scenario: the model, a params file (default: the paper's scenario); its plant
        section's ``shadow_*`` keys set the filter and the test, ``--set`` style
        ``overrides`` change them.
    :param calibration: a ``calibration.json`` whose ``noise_sigma`` gives the noise per
        channel (default: the scenario's ``shadow_calibration``, else its sensor keys), or
        the output directory of ``timo calibrate``: its ``calibrated.yaml`` is then the model
        (``scenario`` must be None) and its ``calibration.json`` the noise.  A calibration
        marked ``"fit": "misfit"`` is refused unless ``accept_misfit`` (or the scenario's
        ``shadow_accept_misfit``).
    :raises ShadowError: a model or settings the shadow cannot run (exit status 2).
    :raises BagError: a bag that fails its checks or holds no arm (exit status 1).
    """
    from timo_analysis.analysis import load_bag
    from timo_offline.scenario import load_shadow_scenario
    from timo_sim_node.core import shadow

    if calibration is not None and Path(calibration).is_dir():
        scenario = calibrated_model(calibration, scenario)
    model_scenario, settings = load_shadow_scenario(scenario, tuple(overrides))
    if calibration is not None:
        settings = dataclasses.replace(settings, calibration=str(calibration))
    if accept_misfit:
        settings = dataclasses.replace(settings, accept_misfit=True)
    try:
        model = shadow.build_model(model_scenario.plant, model_scenario.run,
                                   model_scenario.realism.sensor, settings)
        notes = shadow.calibration_notes(settings, model_scenario.plant, model_scenario.run,
                                         model_scenario.realism.sensor)
    except ValueError as error:
        raise ShadowError(str(error)) from None
    start = time.perf_counter()
    run = load_bag(bag, namespace=namespace, topics=SHADOW_TOPICS)
    arrays = run.arrays()
    source = settings.input_source
    if source == 'auto':
        source = ('applied_command' if len(run.joint_states.get(twin_topics.APPLIED_COMMAND, ()))
                  else 'command')
    if len(run.joint_states.get(source, ())) == 0:
        raise BagError(f'{bag}: no {source} messages: the shadow needs the inputs the arm '
                       'applied (applied_command, else command)')
    stamps = run[twin_topics.BOUNDARY_STATE].stamp_ns
    inputs = shadow_inputs(arrays, source)
    hold = recorded_hold(run, arrays, source, inputs)
    read = time.perf_counter() - start
    start = time.perf_counter()
    result = shadow.run_shadow(model, stamps, arrays['measurement'], inputs, source, hold=hold)
    seconds = time.perf_counter() - start
    out = Path(out) if out is not None else Path(bag) / 'shadow'
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    summary['bag'] = str(bag)
    summary['scenario'] = str(scenario) if scenario is not None else 'paper'
    summary['calibration'] = settings.calibration or None
    summary['notes'] = notes + shadow.unused_options(model_scenario.realism)
    path = out / 'shadow.json'
    path.write_text(json.dumps(summary, indent=2) + '\n')
    files = [path]
    if plots:
        files += write_plots(result, arrays, out)
    return ShadowReport(result, out, summary, files, read, seconds)


def calibrated_model(directory: str | Path, scenario: str | Path | None) -> Path:
    """The model of a ``timo calibrate`` output directory, its ``calibrated.yaml``
    (ShadowError when it has none, or when a ``scenario`` is given too: two models)."""
    from timo_sim_node.core import shadow

    directory = Path(directory)
    if scenario is not None:
        raise ShadowError(
            f'--scenario {scenario} and --calibration {directory} (a calibration directory) '
            f'both give the model: give --calibration {directory} alone (its '
            f'{shadow.CALIBRATED_MODEL_FILE} is the model; --set changes the shadow_* keys) '
            f'or --calibration {directory / shadow.CALIBRATION_FILE} for its noise alone')
    missing = [name for name in (shadow.CALIBRATED_MODEL_FILE, shadow.CALIBRATION_FILE)
               if not (directory / name).is_file()]
    if missing:
        raise ShadowError(f'--calibration {directory}: a directory without '
                          f'{" and ".join(missing)}: give the output directory of timo '
                          f'calibrate (or a {shadow.CALIBRATION_FILE} with --scenario)')
    return directory / shadow.CALIBRATED_MODEL_FILE


def write_plots(result, arrays: dict, out: Path) -> list[Path]:
    """``residuals.png`` of a shadow run (module docstring): per channel, measured − predicted
    with its band (left) and the CUSUM with its WARN and ERROR levels (right); events and
    alarms marked."""
    from timo_analysis.report import _mark_events, _pyplot, event_marks
    from timo_sim_node.core import shadow

    plt = _pyplot()
    events = event_marks([types.SimpleNamespace(arrays=arrays)])
    t = result.t
    o = result.outputs
    band = 3.0 * result.model.innovation_std
    s = result.model.settings
    units = _units()
    fig, axes = plt.subplots(layout.MEASUREMENT_SIZE, 2, figsize=(14, 16), sharex=True)
    for i, channel in enumerate(shadow.CHANNELS):
        left, right = axes[i]
        left.plot(t, o.residual[:, i], linewidth=0.4, color='C0', label='measured − predicted',
                  rasterized=True)
        for sign in (1, -1):
            left.axhline(sign * band[i], color='0.4', linestyle='--', linewidth=0.7,
                         label='±3 √S' if sign > 0 else None)
        left.set_ylabel(f'{channel}\n({units[i]})', fontsize=7)
        right.plot(t, o.cusum[:, i], linewidth=0.8, color='C0', label='CUSUM g')
        right.axhline(s.warn_threshold, color='orange', linestyle='--', linewidth=0.8,
                      label='WARN')
        right.axhline(s.error_threshold, color='red', linestyle='--', linewidth=0.8,
                      label='ERROR')
        for alarm in result.alarms:
            if alarm.channel == channel:
                for ax in (left, right):
                    ax.axvline(alarm.t, color='red' if alarm.level == 'ERROR' else 'orange',
                               linewidth=1.0, alpha=0.8)
        for ax in (left, right):
            ax.tick_params(labelsize=7)
            ax.grid(True, alpha=0.3)
            _mark_events(ax, events)
    axes[0, 0].set_title('measured − predicted, band ±3 √S (alarms: orange WARN, red ERROR)')
    axes[0, 1].set_title(f'CUSUM of z² (WARN {s.warn_threshold:g}, ERROR '
                         f'{s.error_threshold:g})')
    for ax in axes[0]:
        ax.legend(fontsize=7, loc='upper right')
    for ax in axes[-1]:
        ax.set_xlabel('t (s)')
    # fixed margins: tight_layout of 20 axes costs seconds
    fig.subplots_adjust(left=0.08, right=0.99, top=0.97, bottom=0.04, hspace=0.25, wspace=0.15)
    path = out / 'residuals.png'
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]


def _units() -> tuple[str, ...]:
    from timo_sim_node.core.realism import MEASUREMENT_UNITS
    return MEASUREMENT_UNITS
