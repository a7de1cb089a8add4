"""The outputs of ``timo calibrate`` in its folder (no ROS import):

- ``calibrated.yaml``: the scenario with the fitted values put in, in the ``--params-file``
  layout (``timo twin``, ``timo sim``, the nodes' ``--params-file`` and
  :func:`timo_offline.scenario.load_scenario` read it as is: checked before it is written);
- ``calibration.json``: ``fit`` ("ok" or "misfit") and the misfit channels with their factor
  (:data:`MISFIT_RULE`), estimates, 95 % intervals, priors and "well"/"weak"/"untrusted" per
  parameter, RMSE per channel on the fitted runs and the holdout (before and after), the
  data-only noise level and the residual RMS per channel (``layout.MEASUREMENT_FIELDS``
  names), the natural frequencies before and after, the correlation matrix, the inputs of
  each bag (topic, namespace, held or sampled and why), the stages of the fit;
- ``report.md`` with the misfit first (when there is one), the tables and the figures (PNG,
  matplotlib's Agg backend): measured vs predicted, residuals with their ±2σ band, residual
  autocorrelation with its 95 % whiteness band ±1.96/√n, the correlation matrix; the holdout
  measured vs predicted.

The outputs appear at once (:func:`write_outputs`): written into a hidden folder beside the
output folder (same file system) and renamed into place at the end, with Ctrl-C held back
during the renames; an interrupted calibration leaves the earlier state (nothing, or the
earlier calibration) and no partial file.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import threading
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from timo_msgs_py import layout
from timo_offline.calibration import (
    BIAS_KEYS,
    CHANNELS,
    DELAY_KEY,
    MISFIT_FACTOR,
    WEAK_NONLINEARITY,
    WEAK_RELATIVE_HALF_WIDTH,
    WEAK_VIF,
    Calibration,
    Recording,
    Replay,
    qualified,
    slenderness,
)
from timo_sim_node.core.realism import MEASUREMENT_UNITS

#: Lags of the residual autocorrelation plot, control periods.
AUTOCORRELATION_LAGS = 200
#: Samples drawn per curve at most (every k-th row of a longer run: the figures of a 19 s run
#: at 2 kHz draw 10 × 38001 points per curve otherwise, seconds of matplotlib for no more
#: visible detail).
PLOT_POINTS = 8000
#: The files written (name → what).
OUTPUTS = {
    'calibrated.yaml': 'the scenario with the fitted values (a --params-file)',
    'calibration.json': 'estimates, intervals, RMSE, noise σ, natural frequencies',
    'report.md': 'tables and figures',
}
#: The figures a calibration may write (``<name>.png``), in the order they are drawn.
FIGURES = ('measured_vs_predicted', 'holdout_measured_vs_predicted', 'residuals',
           'residual_autocorrelation', 'correlation')
#: The misfit test, as calibration.json states it (timo_offline.calibration: why 3).
MISFIT_RULE = (f'misfit: a channel\'s residual RMS > {MISFIT_FACTOR:g} × the noise level '
               'estimated from the data alone (MAD of second differences, floored at the '
               "data's resolution)")


def _number(value: float) -> float | None:
    """A JSON number, or null for a value that is not finite."""
    value = float(value)
    return value if math.isfinite(value) else None


def _channels(values: NDArray) -> dict[str, float | None]:
    return {name: _number(v) for name, v in zip(CHANNELS, values, strict=True)}


def _short(value: float) -> str:
    """2 significant digits, a short exponent: 7.2e-3, 0.47, 3100."""
    if not math.isfinite(value):
        return str(value)
    if value != 0.0 and not 1e-2 <= abs(value) < 1e4:
        mantissa, _, exponent = f'{value:.1e}'.partition('e')
        return f'{mantissa}e{int(exponent)}'
    return f'{float(f"{value:.2g}"):g}'


def misfit_lines(result: Calibration) -> list[str]:
    """One line per misfit channel (empty when the fit is 'ok'): its residual RMS, the data's
    noise level and their ratio, in the channel's unit."""
    lines = []
    for name, factor in result.misfit.items():
        i = CHANNELS.index(name)
        unit = MEASUREMENT_UNITS[i]
        unit = '' if unit == '1' else f' {unit}'
        lines.append(f'MISFIT {name}: residual RMS {_short(result.residual_rms[i])}{unit} is '
                     f'{_short(factor)} × the data\'s noise level '
                     f'{_short(result.data_noise[i])}{unit}: the model does not explain this '
                     'channel')
    return lines


def calibration_document(result: Calibration,
                         namespaces: Mapping[str, tuple[str, str]] | None = None
                         ) -> dict[str, Any]:
    """The content of ``calibration.json`` (the issue's schema, plus the fit's details).

    :param namespaces: bag source → (namespace read, why), as ``timo calibrate`` chose it.
    """
    namespaces = namespaces or {}
    parameters = {}
    for key, p in result.parameters.items():
        parameters[qualified(key)] = {
            'estimate': _number(p.estimate) if key != DELAY_KEY else int(p.estimate),
            'ci95': [_number(p.ci95[0]), _number(p.ci95[1])],
            'prior': _number(p.prior) if key != DELAY_KEY else int(p.prior),
            'constrained': p.constrained,
            'relative_half_width': _number(p.relative_half_width),
            'vif': _number(p.vif),
            'curvature': [_number(c) for c in p.curvature],
            'profile_ci95': None if p.profile_ci95 is None else [
                _number(p.profile_ci95[0]), _number(p.profile_ci95[1])],
            'why': p.why,
        }
    holdout = None
    if result.holdout_rmse is not None:
        holdout = {label: _channels(v) for label, v in result.holdout_rmse.items()}
    def inputs(r: Recording) -> dict[str, Any]:
        entry: dict[str, Any] = {'bag': r.source, 'topic': r.input_topic}
        if r.source in namespaces:
            entry['namespace'], entry['namespace_why'] = namespaces[r.source]
        entry['held'] = dict(zip(layout.COMMAND_FIELDS, r.held, strict=True))
        hold = getattr(r, 'hold', None)
        if hold is not None:
            entry['why'] = dict(zip(layout.COMMAND_FIELDS, hold.reasons, strict=True))
        entry['notes'] = list(getattr(r, 'notes', ()))
        return entry

    return {
        'fit': result.fit,
        'misfit': {name: _number(f) for name, f in result.misfit.items()},
        'misfit_rule': MISFIT_RULE,
        'parameters': parameters,
        'data_noise': _channels(result.data_noise),
        'residual_rms': _channels(result.residual_rms),
        'rmse': _channels(result.rmse),
        'rmse_prior': _channels(result.rmse_prior),
        'holdout_rmse': holdout,
        'noise_sigma': _channels(result.noise_sigma),
        'natural_frequencies': {
            'prior': [_number(f) for f in result.frequencies_prior],
            'fitted': [_number(f) for f in result.frequencies],
            'fitted_ci95': [[_number(lo), _number(hi)] for lo, hi in result.frequencies_ci95],
            'unit': 'Hz',
            'note': 'first non-zero modes of the linearised plant (a free hub\'s rigid '
                    'rotation left out)',
        },
        'correlation': {'keys': [qualified(k) for k in result.correlation_keys],
                        'matrix': [[_number(v) for v in row] for row in result.correlation]},
        'units': dict(zip(CHANNELS, MEASUREMENT_UNITS, strict=True)),
        'bags': [r.source for r in result.recordings],
        'holdout': result.holdout_source,
        'inputs': [inputs(r) for r in result.recordings],
        'holdout_inputs': None if result.holdout is None else inputs(result.holdout),
        'cost_per_dof': _number(result.cost_per_dof),
        'residuals': result.residual_count,
        'thresholds': {'weak_relative_half_width': WEAK_RELATIVE_HALF_WIDTH,
                       'weak_vif': WEAK_VIF, 'weak_nonlinearity': WEAK_NONLINEARITY},
        'stages': [{'name': s.name, 'window_s': s.window, 'replays': s.evaluations,
                    'cost_per_dof': _number(s.cost_per_dof), 'seconds': round(s.seconds, 3),
                    'sensor_delay': s.delay} for s in result.stages],
        'seconds': round(result.seconds, 3),
        'replays': result.evaluations,
    }


def calibrated_yaml(result: Calibration) -> str:
    """The text of ``calibrated.yaml``: a comment saying where it came from, then the
    calibrated scenario (:meth:`Scenario.to_yaml_dict`)."""
    header = ['# timo calibrate: the scenario with the fitted values of '
              + ', '.join(qualified(k) for k in result.keys),
              '# fitted to ' + ', '.join(r.source for r in result.recordings)
              + '; intervals and RMSE in calibration.json']
    body = yaml.safe_dump(result.calibrated.to_yaml_dict(), sort_keys=False)
    return '\n'.join(header) + '\n' + body


Progress = Callable[[str], None]


def write_outputs(result: Calibration, out: str | Path, plots: bool = True,
                  progress: Progress | None = None,
                  namespaces: Mapping[str, tuple[str, str]] | None = None) -> dict[str, Path]:
    """Write calibrated.yaml, calibration.json, report.md (and the figures) into ``out``, all
    at once: into a hidden folder beside ``out`` first, then renamed into place
    (:func:`_commit`); an exception or Ctrl-C before that leaves ``out`` as it was and removes
    the hidden folder.  An earlier calibration in ``out`` (the caller allowed it: ``timo
    calibrate --overwrite``) is replaced only then, its outputs that this one does not write
    (a holdout figure) removed; other files in ``out`` are kept.

    ``calibrated.yaml`` is read back with the nodes' rules (:func:`load_scenario`) before it is
    kept: a file the nodes would refuse is an error here, not at the next ``timo twin``.

    :param progress: called with a line before each figure is drawn.
    :param namespaces: bag source → (namespace read, why), for calibration.json's inputs.
    :return: name → final path of every file written.
    """
    from timo_offline.scenario import load_scenario

    out = Path(out)
    where = out.resolve()
    where.parent.mkdir(parents=True, exist_ok=True)
    staging = where.parent / f'.{where.name}.partial-{uuid.uuid4().hex[:12]}'
    staging.mkdir()
    try:
        text = calibrated_yaml(result)
        path = staging / 'calibrated.yaml'
        path.write_text(text)
        if load_scenario(path) != result.calibrated:
            raise RuntimeError('calibrated.yaml does not read back as the calibrated scenario')
        document = calibration_document(result, namespaces)
        (staging / 'calibration.json').write_text(json.dumps(document, indent=2) + '\n')
        figures = write_figures(result, staging, progress) if plots else {}
        (staging / 'report.md').write_text(report_markdown(result, figures))
        names = ['calibrated.yaml', 'calibration.json', *(p.name for p in figures.values()),
                 'report.md']
        _commit(staging, out, names)
    except BaseException:
        with _signals_held():
            shutil.rmtree(staging, ignore_errors=True)
        raise
    written = {'calibrated.yaml': out / 'calibrated.yaml',
               'calibration.json': out / 'calibration.json'}
    written.update({name: out / path.name for name, path in figures.items()})
    written['report.md'] = out / 'report.md'
    return written


def earlier_outputs(out: Path) -> list[Path]:
    """The files of an earlier calibration in ``out`` (:data:`OUTPUTS` and :data:`FIGURES`)."""
    names = list(OUTPUTS) + [f'{name}.png' for name in FIGURES]
    return [out / name for name in names if (out / name).is_file()]


def _commit(staging: Path, out: Path, names: Sequence[str]) -> None:
    """Put the files ``names`` of ``staging`` into ``out`` with Ctrl-C held back: a rename of
    the folder when ``out`` does not exist (or is empty), else one rename per file (atomic
    each, on the same file system) and the earlier outputs not written again removed."""
    with _signals_held():
        if not out.exists() or (out.is_dir() and not any(out.iterdir())):
            os.replace(staging, out)
            return
        for name in names:
            os.replace(staging / name, out / name)
        for path in earlier_outputs(out):
            if path.name not in names:
                path.unlink()
        staging.rmdir()


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM held back inside the block, then handled as they would have been
    (Ctrl-C: KeyboardInterrupt once the block is done).  Python's handlers are swapped, not
    the thread's signal mask: the kernel may deliver a signal to any thread (numba's, BLAS's),
    and Python runs every handler in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    kept = {}
    for number in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(number) is not None:       # None: a handler not set from Python
            kept[number] = signal.signal(number, lambda n, frame: received.append(n))
    try:
        yield
    finally:
        for number, handler in kept.items():
            signal.signal(number, handler)
        for number in dict.fromkeys(received):
            signal.raise_signal(number)


# --- figures ----------------------------------------------------------------------------------

def _predictions(result: Calibration, recording: Recording) -> NDArray[np.float64]:
    replay = Replay(result.scenario, recording.rows)
    return replay.predict(result.values, recording)


def _stride(rows: int) -> int:
    return max(1, -(-rows // PLOT_POINTS))


def _drawn(every: int) -> str:
    return f'; every {every}th sample drawn' if every > 1 else ''


def _grid_axes(plt, title: str):
    fig, axes = plt.subplots(5, 2, figsize=(12, 11), sharex=True)
    fig.suptitle(title, fontsize=10)
    return fig, axes.T.ravel()          # left column: values, right column: rates


def write_figures(result: Calibration, out: Path, progress: Progress | None = None
                  ) -> dict[str, Path]:
    """The PNG figures of the report (name → path), a ``progress`` line before each."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    figures: dict[str, Path] = {}
    recording = result.recordings[0]

    drawn = [0]
    count = len(FIGURES) - (result.holdout is None)

    def drawing(name: str) -> None:
        drawn[0] += 1
        if progress is not None:
            progress(f'drawing figure {drawn[0]} of {count}: {name}.png')

    def save(fig, name: str, axes=None, xlabel: str = 't (s)') -> None:
        for ax in (axes[4], axes[9]) if axes is not None else ():
            ax.set_xlabel(xlabel)
        fig.tight_layout()
        figures[name] = out / f'{name}.png'
        fig.savefig(figures[name], dpi=100)
        plt.close(fig)
    predicted = _predictions(result, recording)
    t = np.arange(recording.rows) * recording.period
    residual = recording.measurement - predicted
    order = [0, 2, 4, 6, 8, 1, 3, 5, 7, 9]      # values left, rates right

    def channel_label(i: int) -> str:
        return f'{CHANNELS[i]} ({MEASUREMENT_UNITS[i]})'

    def measured_vs_predicted(rec: Recording, pred: NDArray, name: str, title: str) -> None:
        drawing(name)
        every = _stride(rec.rows)
        time_axis = (np.arange(rec.rows) * rec.period)[::every]
        before = Replay(result.scenario, rec.rows).predict(result.prior_values, rec)
        fig, axes = _grid_axes(plt, title + _drawn(every))
        for ax, i in zip(axes, order, strict=True):
            ax.plot(time_axis, rec.measurement[::every, i], color='0.6', lw=0.6,
                    label='measured')
            ax.plot(time_axis, before[::every, i], color='C1', lw=0.7, ls=':', label='prior')
            ax.plot(time_axis, pred[::every, i], color='C0', lw=0.9, label='calibrated')
            low, high = np.nanmin(rec.measurement[:, i]), np.nanmax(rec.measurement[:, i])
            margin = 0.25 * (high - low) + 1e-300
            ax.set_ylim(low - margin, high + margin)    # the prior may leave the range
            ax.set_ylabel(channel_label(i), fontsize=8)
        axes[0].legend(fontsize=8, loc='upper right')
        save(fig, name, axes)

    measured_vs_predicted(recording, predicted, 'measured_vs_predicted',
                          f'{recording.source}\nmeasured vs predicted: the recorded inputs '
                          'replayed open loop with the prior and the calibrated values')
    if result.holdout is not None:
        measured_vs_predicted(result.holdout, _predictions(result, result.holdout),
                              'holdout_measured_vs_predicted',
                              f'holdout (not fitted) {result.holdout.source}\nmeasured vs '
                              'predicted with the prior and the calibrated values')

    drawing('residuals')
    every = _stride(recording.rows)
    fig, axes = _grid_axes(plt, 'residuals (measured − predicted) and ±2σ' + _drawn(every))
    for ax, i in zip(axes, order, strict=True):
        ax.plot(t[::every], residual[::every, i], color='C0', lw=0.4)
        band = 2.0 * result.noise_sigma[i]
        ax.axhline(band, color='C3', lw=0.8, ls='--')
        ax.axhline(-band, color='C3', lw=0.8, ls='--')
        ax.set_ylabel(channel_label(i), fontsize=8)
    save(fig, 'residuals', axes)

    drawing('residual_autocorrelation')
    lags, acf = residual_autocorrelation(residual[recording.present])
    band = whiteness_band(int(recording.present.sum()))
    fig, axes = _grid_axes(plt, 'residual autocorrelation, lags 1 to '
                           f'{lags[-1]} (95 % band of white noise ±1.96/√n shaded)')
    for ax, i in zip(axes, order, strict=True):
        ax.vlines(lags[1:] * recording.period * 1e3, 0.0, acf[1:, i], color='C0', lw=0.8)
        ax.axhspan(-band, band, color='C3', alpha=0.2, lw=0)
        top = max(3.0 * band, 1.2 * float(np.max(np.abs(acf[1:, i]), initial=0.0)))
        ax.set_ylim(-top, top)
        ax.set_ylabel(CHANNELS[i], fontsize=8)
    save(fig, 'residual_autocorrelation', axes, 'lag (ms)')

    drawing('correlation')
    keys = list(result.correlation_keys)
    size = len(keys)
    fig, ax = plt.subplots(figsize=(2.0 + 0.45 * size, 1.5 + 0.45 * size))
    image = ax.imshow(result.correlation, vmin=-1.0, vmax=1.0, cmap='RdBu_r')
    ax.set_xticks(range(size), keys, rotation=90, fontsize=7)
    ax.set_yticks(range(size), keys, fontsize=7)
    fig.colorbar(image, ax=ax, shrink=0.8, label='correlation of the estimates')
    ax.set_title('correlation matrix', fontsize=9)
    save(fig, 'correlation')
    return figures


def whiteness_band(n: int) -> float:
    """Half-width of the 95 % band of a white residual's autocorrelation at lags ≥ 1."""
    return 1.96 / math.sqrt(max(n, 1))


def whiteness(recording: Recording, residual: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per channel, the fraction of lags 1..L whose residual autocorrelation leaves the 95 %
    band (about 0.05 for white residuals; MATLAB's ``resid`` makes the same test at 99 %)."""
    present = residual[recording.present]
    _, acf = residual_autocorrelation(present)
    return np.mean(np.abs(acf[1:]) > whiteness_band(present.shape[0]), axis=0)


def residual_autocorrelation(residual: NDArray[np.float64], lags: int = AUTOCORRELATION_LAGS
                             ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """(lags 0..L, (L+1, channels) autocorrelation) of each residual channel (biased
    estimator, FFT; 0 for a constant channel)."""
    x = residual - residual.mean(axis=0)
    n = x.shape[0]
    lags = min(lags, n - 1)
    size = 1 << (2 * n - 1).bit_length()
    spectrum = np.fft.rfft(x, size, axis=0)
    acov = np.fft.irfft(spectrum * np.conj(spectrum), size, axis=0)[:lags + 1]
    with np.errstate(divide='ignore', invalid='ignore'):
        acf = np.where(acov[0] > 0, acov / acov[0], 0.0)
    return np.arange(lags + 1), acf


# --- report.md ---------------------------------------------------------------------------------

def _g(value: float, digits: int = 6) -> str:
    if value is None or not math.isfinite(value):
        return '∞' if value is not None and value > 0 else '—'
    return f'{value:.{digits}g}'


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ['| ' + ' | '.join(header) + ' |', '| ' + ' | '.join('---' for _ in header) + ' |']
    lines += ['| ' + ' | '.join(row) + ' |' for row in rows]
    return lines


def report_markdown(result: Calibration, figures: dict[str, Path]) -> str:
    """The text of ``report.md``."""
    l_over_r, l_over_h = slenderness(result.calibrated.plant)
    lines = ['# Calibration report', '']
    if result.fit == 'misfit':
        lines += ['## MISFIT: the model does not explain the data', '',
                  f'{len(result.misfit)} of {len(CHANNELS)} channels leave residuals above '
                  f'{MISFIT_FACTOR:g} × the noise level estimated from the data alone (MAD of '
                  "second differences, floored at the data's resolution). No parameter is "
                  'labelled "well" (they are "untrusted"): the estimates, intervals and '
                  'calibrated.yaml describe the least-squares fit of a model that misses '
                  'something (an unmodelled lag, inputs replayed as the arm did not apply '
                  'them, a wrong model), not the arm. `timo calibrate` exits with status 3 '
                  '(0 with --accept-misfit); `timo shadow` and the shadow node refuse this '
                  'calibration unless told to accept it.', '']
        rows = []
        for name, factor in result.misfit.items():
            i = CHANNELS.index(name)
            unit = MEASUREMENT_UNITS[i]
            rows.append([f'`{name}`', f'{_g(result.residual_rms[i], 3)} {unit}',
                         f'{_g(result.data_noise[i], 3)} {unit}', f'**{_g(factor, 3)}**'])
        lines += _table(('channel', 'residual RMS', 'noise level (data alone)',
                         'residual / noise'), rows)
        lines += ['']
    sources = ', '.join(r.source for r in result.recordings)
    lines += [f'Fitted {", ".join(result.keys)} to {sources}'
              f' ({result.residual_count} residuals, cost/dof {result.cost_per_dof:.4g}, '
              f'{result.evaluations} replays, {result.seconds:.1f} s). Inputs replayed open '
              f'loop from `{result.recordings[0].input_topic}`: '
              + ', '.join(f'{n} {"held" if h else "sampled"}' for n, h in zip(
                  ('u', 'γ1', 'γ2'), result.recordings[0].held, strict=True)) + '.', '',
              '## Parameters', '',
              f'"weak": the 95 % interval\'s half-width exceeds {WEAK_RELATIVE_HALF_WIDTH:.0%} '
              'of the estimate (a bias: the channel\'s σ), the parameter is nearly collinear with '
              f'the others (variance inflation factor ≥ {WEAK_VIF:g}), or the cost is not '
              'quadratic over the interval (Δχ² at its ends outside '
              f'[{WEAK_NONLINEARITY ** -2:.2f}, {WEAK_NONLINEARITY ** 2:.2f}] × the 3.84 of a '
              'quadratic: the interval is off by more than '
              f'{100 * (WEAK_NONLINEARITY - 1):.0f} % on a side). A weak parameter\'s '
              'profile-likelihood interval is in "why". "untrusted": the calibration is a '
              'misfit (no interval of a model that misses the data holds).', '']
    rows = []
    for key, p in result.parameters.items():
        if key == DELAY_KEY:
            width = '—'
        elif key in BIAS_KEYS:
            half = (p.ci95[1] - p.ci95[0]) / 2.0
            width = f'{half / result.noise_sigma[BIAS_KEYS.index(key)]:.2g} σ'
        else:
            width = f'{100 * p.relative_half_width:.2g} %'
        rows.append([f'`{qualified(key)}`', _g(p.prior), _g(p.estimate, 7),
                     f'[{_g(p.ci95[0], 7)}, {_g(p.ci95[1], 7)}]', width, _g(p.vif, 3),
                     ' / '.join(_g(c, 3) for c in p.curvature), f'**{p.constrained}**',
                     p.why or ''])
    lines += _table(('parameter', 'prior', 'estimate', '95 % interval', 'half-width', 'VIF',
                     'Δχ² at the ends / 3.84', 'constrained', 'why'), rows)
    lines += ['', f'The calibrated link has l/r = {l_over_r:.3g} (r = √(Iρ/ρ), its radius of '
              f'gyration), l/h = {l_over_h:.3g} for a rectangular section: '
              + ('slender (Euler–Bernoulli regime above l/h ≈ 19): shear and rotary inertia '
                 'shape its low modes little.' if l_over_h > 19 else
                 'not slender (the Euler–Bernoulli vs Timoshenko evidence switches near '
                 'l/h ≈ 19): shear and rotary inertia shape its low modes, and the boundary '
                 'measurement sees them.'), '']
    keys = list(result.correlation_keys)
    lines += ['## Correlation matrix of the estimates', '']
    lines += _table([''] + [f'`{k}`' for k in keys],
                    [[f'`{k}`'] + [f'{v:+.3f}' for v in row]
                     for k, row in zip(keys, result.correlation, strict=True)])
    if 'correlation' in figures:
        lines += ['', '![](correlation.png)']
    lines += ['', '## Fit per channel', '']
    recording = result.recordings[0]
    white = whiteness(recording, recording.measurement - _predictions(result, recording))
    header = ['channel', 'unit', 'noise level (data alone)', 'RMSE prior', 'RMSE calibrated',
              'RMSE / noise level',
              f'lags outside the whiteness band (1-{AUTOCORRELATION_LAGS})']
    if result.holdout_rmse is not None:
        header += ['holdout RMSE prior', 'holdout RMSE calibrated', 'holdout / σ']
    rows = []
    for i, name in enumerate(CHANNELS):
        ratio = _g(result.residual_rms[i] / result.data_noise[i], 3)
        row = [name, MEASUREMENT_UNITS[i], _g(result.data_noise[i], 4),
               _g(result.rmse_prior[i], 4), _g(result.rmse[i], 4),
               f'**{ratio}** (misfit)' if name in result.misfit else ratio,
               f'{100 * white[i]:.3g} %']
        if result.holdout_rmse is not None:
            after = result.holdout_rmse['after'][i]
            row += [_g(result.holdout_rmse['before'][i], 4), _g(after, 4),
                    f'{after / result.noise_sigma[i]:.3g}']
        rows.append(row)
    lines += _table(header, rows)
    lines += ['', 'The noise level is estimated from the data alone (MAD of second differences, '
              "floored at the data's resolution): a model that explains a channel leaves an "
              f'RMSE near it; above {MISFIT_FACTOR:g} × it the channel is a misfit. The '
              'holdout, a run not fitted, is the independent check.']
    lines += ['', '## Natural frequencies (linearised plant, Hz)', '']
    lines += _table(('mode', 'prior', 'calibrated', '95 % interval'), [
        [str(i + 1), _g(a), _g(b), f'[{_g(c[0])}, {_g(c[1])}]'] for i, (a, b, c) in enumerate(
            zip(result.frequencies_prior, result.frequencies, result.frequencies_ci95,
                strict=True))])
    lines += ['', '## Stages', '',
              'Continuation over the run\'s length: the first window from the prior and '
              'Latin-hypercube starts, then windows doubling to the whole run, each starting '
              'from the last estimate; σ per channel re-estimated from the residuals after each '
              'stage.', '']
    lines += _table(('stage', 'window (s)', 'sensor delay', 'replays', 'cost/dof', 's'), [
        [s.name, _g(s.window, 4), str(s.delay), str(s.evaluations), _g(s.cost_per_dof, 4),
         f'{s.seconds:.2f}'] for s in result.stages])
    lines += ['', '## Figures', '']
    captions = {
        'measured_vs_predicted': 'measured (grey) vs predicted with the prior (dotted) and the '
                                 'calibrated values (blue, over the measured where they agree)',
        'residuals': 'residuals with ±2σ',
        'residual_autocorrelation': 'residual autocorrelation (white noise stays in the band)',
        'holdout_measured_vs_predicted': 'holdout: measured vs predicted',
    }
    for name, caption in captions.items():
        if name in figures:
            lines += [f'{caption}:', '', f'![]({figures[name].name})', '']
    return '\n'.join(lines) + '\n'
