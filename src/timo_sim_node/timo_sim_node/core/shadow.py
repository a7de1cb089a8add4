"""The shadow twin's numerics: the plant model run beside an arm, corrected by its
measurements, and a sequential test on what it failed to predict (no ROS import).

A shadow twin takes an arm's boundary measurements y_k (``boundary_state``) and the inputs
a_k it applied (``applied_command``, else its ``command``) as they arrive, integrates this
package's plant model (eqs. 2-7, the same kernel as the arm's twin) from one stamp to the
next, and compares: the innovation ν_k = y_k − ŷ_k is what the model did not predict.

**Why a correction, and which.**  The model cannot run open loop beside the arm: the hub is
free (eq. 7 has no restoring term, so θ is a double integrator: an error in θ̇ grows θ's error
linearly for ever) and the link is undamped (every error in a flexible mode rings for ever).
Any start-up error, any unmodelled load, keeps or grows.  The state is corrected by a
**steady-state Kalman filter**:

    x̂_{k|k−1} = Φ(x̂_{k−1|k−1}, a, d)          the plant kernel over one control period
    ν_k = y_k − (C x̂_{k|k−1} + b)                C: the boundary observers, b: sensor bias
    x̂_{k|k} = x̂_{k|k−1} + L ν_k

The model is linear, so its one-period map x ↦ A x + (inputs) is exact, and A, C are taken
from the kernel and the observers themselves (applied to the unit vectors of the state).  The
gain L = P Cᵀ S⁻¹, S = C P Cᵀ + R, comes from the discrete algebraic Riccati equation
P = A (P − P Cᵀ S⁻¹ C P) Aᵀ + Q (SciPy ``solve_discrete_are``), solved once: a constant gain
costs one (4N+2) × 10 product a period, where a full Kalman covariance update would cost
O(N³).  Preferred to re-anchoring the boundary values on the measurements, which would copy
the sensor noise into the state, leave the link's interior (ω, φ along z: not measured)
uncorrected and put kinks into it; and to a hand-placed observer, because the Kalman filter
also predicts the innovation covariance S, which is what makes the residuals testable.

Process noise Q (what the model allows the arm to do that it does not predict), as
generalised forces the physics knows (:class:`ShadowSettings`): unknown boundary loads on
u, γ1, γ2 held over a period (σ 0.01 N, N m by default: they keep the free hub's rigid mode
corrected, and being small they leave the tip's and the hub's inertia to the model, which is
what a payload changes), and a distributed load along the link (σ 0.05 N/m and 0.5 N m/m, as
random impulses on every node: the flexible modes are then tracked from the measurements,
so a model whose stiffnesses and inertias are off by 0.5-2 % (a calibration's accuracy) does
not ring against the arm, measured in bench/shadow.py; the price is a band wider than the
sensor's on the two slope rates).  Measurement noise R = diag(σ_i²) from
``calibration.json``'s ``noise_sigma`` or else the model's own sensor keys (σ² + q²/12 of
``noise_<q>``, ``quantisation_<q>``).

**The test.**  With the model right, z_k,i = ν_k,i / √S_ii has the variance and correlation
the filter's error dynamics predict for the sensor noise (tested; variance 1 where the band
is the sensor's, below 1 where Q widens it).  A fault changes that: a payload picked up
makes the tip's inertia wrong, and the tip rates' innovations grow.  Each channel runs
Page's CUSUM on z² (a χ²₁ variable):

    g_k = min(max(0, g_{k−1} + z_k² − c), 2 h_error),   c = ln r / (1 − 1/r)

the log-likelihood-ratio test of an innovation variance r times the predicted one (default
r = 4, an RMS twice the band), chosen over a windowed χ² because it is the quickest detector
of a change in distribution for a given false-alarm rate (Lorden, Moustakides) and needs no
window: it accumulates evidence from the change on and forgets the past at rate c − 1 per
sample.  A mean shift shows in it too (E z² = 1 + μ²).  WARN when g ≥ h_warn, ERROR when
g ≥ h_error, back to OK when g has returned to 0; the ceiling bounds the time to return.
Under no fault the increment has mean 1 − c < 0, and with r = 4 the root of
E e^{θ(z² − c)} = 1 is θ* = (1 − 1/r)/2 = 0.375, so the mean run to a false alarm grows like
e^{θ* h} / (θ* (c − 1)) (Siegmund's approximation): about 2e10 samples per channel at the
default h_warn = 60, four months at 2 kHz, against 1.2e6 samples in ten healthy runs of 60 s;
the largest g seen there is near ln(1.2e6)/θ* ≈ 37 (bench/shadow.py).

Starting: from the model's initial state when the first measurement is that of t = 0 (the
arm started as the model does), else from the link at rest with θ, θ̇ measured; no test for
``settle_time`` after either, while the filter forgets a wrong start and while the arm's own
start-up transient passes (the paper's initial shape rings every mode at full amplitude, and
a model off by 0.5-2 % alarms there, not later: bench/shadow.py).

Arrays: :func:`timo_sim_node.core.shadow_compiled.shadow_rows` (compiled, what the node and
``timo shadow`` run) and :func:`shadow_rows_reference` (numpy, readable; tests compare them).
"""
from __future__ import annotations

import collections
import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py import layout
from timo_sim_node.core import input_hold, reference
from timo_sim_node.core.discretisation import lumped_masses
from timo_sim_node.core.observers import measure_into
from timo_sim_node.core.parameters import PlantParameters
from timo_sim_node.core.plant import InitialState, Plant, rest_state
from timo_sim_node.core.realism import Realism, SensorModel
from timo_sim_node.core.run import RunSettings

#: The measured channels the shadow compares (``layout.MEASUREMENT_FIELDS`` order).
CHANNELS: tuple[str, ...] = layout.MEASUREMENT_FIELDS
INPUT_SOURCES = ('auto', 'applied_command', 'command')
INPUT_HOLDS = ('auto', 'zero_order', 'first_order')
#: Levels of a channel (and of the diagnostics), as DiagnosticStatus orders them.
OK, WARN, ERROR = 0, 1, 2
LEVEL_NAMES = ('OK', 'WARN', 'ERROR')
#: Largest grid of a shadow model: the Riccati equation is solved densely, O((4N+2)³) (about
#: 1 s at N = 20 here, a minute at N = 80).
MAX_SHADOW_SEGMENTS = 80
#: Prefix of the shadow's parameters in the plant section (``shadow_<field>``).
PREFIX = 'shadow_'


@dataclass(frozen=True)
class ShadowSettings:
    """How the shadow twin corrects and tests (module docstring); node parameters
    ``shadow_<field>`` of the plant section.

    :param tip_force_noise: σ of an unknown tip force held over a control period, N (>= 0).
    :param hub_torque_noise: σ of an unknown hub torque, N m (>= 0).
    :param tip_torque_noise: σ of an unknown tip torque, N m (>= 0).
    :param distributed_force_noise: σ of an unknown transverse load along the link, N/m
        (>= 0), as impulses of one control period on every node.
    :param distributed_moment_noise: σ of an unknown distributed moment, N m/m (>= 0).
    :param variance_ratio: r, the innovation variance (× the predicted one) the CUSUM is
        tuned to detect (> 1).
    :param warn_threshold: h_warn of the CUSUM (> 0).
    :param error_threshold: h_error (>= h_warn).
    :param settle_time: s without test after each start (>= 0): the filter forgets a start
        from rest, and the arm's own start-up transient (the paper's initial shape rings every
        mode at full amplitude) passes, in which a model off by 0.5-2 % shows as alarms.
    :param input_source: 'auto' (applied_command when the arm publishes it, else command),
        'applied_command' or 'command'.
    :param input_hold: 'auto' (per input, as :mod:`timo_sim_node.core.input_hold` rules:
        zero order where the input is held, first order where it is sampled; see
        :func:`first_order_inputs`), 'zero_order' or 'first_order' (all three).
    :param channels: the channels tested, names separated by spaces or commas ('' : all ten;
        every channel is still used for the correction).
    :param calibration: path of a ``calibration.json`` whose ``noise_sigma`` gives the noise
        per channel, or of a ``timo calibrate`` output directory (its ``calibration.json``;
        the model must then be its ``calibrated.yaml``: checked) ('' : the model's own
        ``noise_<q>`` and ``quantisation_<q>``).  A calibration marked ``"fit": "misfit"``
        (``timo calibrate``: the model does not explain the data) is refused.
    :param accept_misfit: use a calibration marked misfit all the same (its noise levels are
        the data's, but its model missed something: expect alarms that are the model's).
    """

    tip_force_noise: float = 0.01
    hub_torque_noise: float = 0.01
    tip_torque_noise: float = 0.01
    distributed_force_noise: float = 0.05
    distributed_moment_noise: float = 0.5
    variance_ratio: float = 4.0
    warn_threshold: float = 60.0
    error_threshold: float = 120.0
    settle_time: float = 4.0
    input_source: str = 'auto'
    input_hold: str = 'auto'
    channels: str = ''
    calibration: str = ''
    accept_misfit: bool = False

    def __post_init__(self) -> None:
        for name in ('tip_force_noise', 'hub_torque_noise', 'tip_torque_noise',
                     'distributed_force_noise', 'distributed_moment_noise', 'settle_time'):
            _check_float(self, name, low=0.0)
        if not any((self.tip_force_noise, self.hub_torque_noise, self.tip_torque_noise,
                    self.distributed_force_noise, self.distributed_moment_noise)):
            raise ValueError(f'{PREFIX}tip_force_noise = ... = {PREFIX}distributed_moment_noise '
                             '= 0: the model would claim to be exact and the filter could not '
                             'correct it; give at least one process noise > 0')
        _check_float(self, 'variance_ratio', low=1.0, strict=True)
        _check_float(self, 'warn_threshold', low=0.0, strict=True)
        _check_float(self, 'error_threshold', low=0.0)
        if self.error_threshold < self.warn_threshold:
            raise ValueError(f'{PREFIX}error_threshold = {self.error_threshold!r} is out of '
                             f'range: must be >= {PREFIX}warn_threshold = '
                             f'{self.warn_threshold!r}')
        for name, allowed in (('input_source', INPUT_SOURCES), ('input_hold', INPUT_HOLDS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f'{PREFIX}{name} = {getattr(self, name)!r} is not known: must '
                                 f'be one of {list(allowed)}')
        self.tested_channels()
        if not isinstance(self.calibration, str):
            raise ValueError(f'{PREFIX}calibration = {self.calibration!r} must be a path (text)')
        if not isinstance(self.accept_misfit, (bool, np.bool_)):
            raise ValueError(f'{PREFIX}accept_misfit = {self.accept_misfit!r} must be true or '
                             'false')

    def tested_channels(self) -> tuple[bool, ...]:
        """Per channel of :data:`CHANNELS`: tested or not (ValueError for an unknown name)."""
        if not isinstance(self.channels, str):
            raise ValueError(f'{PREFIX}channels = {self.channels!r} must be channel names in '
                             'one text')
        names = self.channels.replace(',', ' ').split()
        unknown = [n for n in names if n not in CHANNELS]
        if unknown:
            raise ValueError(f'{PREFIX}channels = {self.channels!r}: {unknown} not known: must '
                             f'be among {list(CHANNELS)} ("" : all)')
        return tuple(not names or name in names for name in CHANNELS)

    @property
    def cusum_offset(self) -> float:
        """c = ln r / (1 − 1/r): the CUSUM's drift on z² (the LLR of variance r vs 1)."""
        r = self.variance_ratio
        return math.log(r) / (1.0 - 1.0 / r)

    @property
    def ceiling(self) -> float:
        """The CUSUM's upper bound, 2 h_error: a fault that ends is cleared within about
        2 h_error / (c − 1) samples."""
        return 2.0 * self.error_threshold

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> ShadowSettings:
        """From plant-section values by key ``shadow_<field>`` (missing keys: defaults)."""
        return cls(**{f.name: values[PREFIX + f.name] for f in fields(cls)
                      if PREFIX + f.name in values})


def _check_float(settings: ShadowSettings, name: str, low: float, strict: bool = False
                 ) -> None:
    value = getattr(settings, name)
    if isinstance(value, bool) or not isinstance(value, float) or not math.isfinite(value):
        raise ValueError(f'{PREFIX}{name} = {value!r} is out of range: must be a finite float')
    if value < low or (strict and value == low):
        raise ValueError(f'{PREFIX}{name} = {value!r} is out of range: must be '
                         f'{">" if strict else ">="} {low:g}')


def _key_docs() -> dict[str, tuple[Any, str, tuple[type, Any, Any] | None]]:
    """``shadow_<field>`` → (default, description with unit, declared range or None)."""
    docs = {
        'tip_force_noise': 'shadow: σ of an unknown tip force the model allows, held over a '
                           'control period, N (>= 0)',
        'hub_torque_noise': 'shadow: σ of an unknown hub torque, N m (>= 0)',
        'tip_torque_noise': 'shadow: σ of an unknown tip torque, N m (>= 0)',
        'distributed_force_noise': 'shadow: σ of an unknown transverse load along the link, '
                                   'N/m (>= 0)',
        'distributed_moment_noise': 'shadow: σ of an unknown distributed moment, N m/m (>= 0)',
        'variance_ratio': 'shadow: innovation variance (× the predicted) the CUSUM is tuned '
                          'to detect (> 1)',
        'warn_threshold': 'shadow: CUSUM level of a WARN (> 0)',
        'error_threshold': 'shadow: CUSUM level of an ERROR (>= the WARN level)',
        'settle_time': 'shadow: s without test after each start (the arm\'s start-up '
                       'transient, a start from rest) (>= 0)',
        'input_source': "shadow: the arm's inputs: 'auto' (applied_command when published, "
                        "else command), 'applied_command' or 'command'",
        'input_hold': "shadow: inputs between samples: 'auto' (per input: zero order where "
                      'held, first order where sampled, timo_sim_node.core.input_hold), '
                      "'zero_order' or 'first_order'",
        'channels': "shadow: the channels tested, e.g. 'hub_angle_rate tip_deflection_rate' "
                    "('' : all ten)",
        'calibration': "shadow: calibration.json whose noise_sigma sets each channel's noise, "
                       'or the output directory of timo calibrate (its calibration.json; the '
                       "model must be its calibrated.yaml) ('' : the noise_<q> and "
                       'quantisation_<q> keys); one marked "fit": "misfit" is refused',
        'accept_misfit': 'shadow: true: use a shadow_calibration marked "fit": "misfit" all '
                         "the same (timo calibrate's model did not explain the data; default "
                         'false: refused)',
    }
    out: dict[str, tuple[Any, str, tuple[type, Any, Any] | None]] = {}
    defaults = ShadowSettings()
    for f in fields(ShadowSettings):
        value = getattr(defaults, f.name)
        if isinstance(value, (str, bool)):
            declared = None
        elif f.name == 'variance_ratio':
            declared = (float, 1.0, 1e6)
        else:
            declared = (float, 0.0, 1e9)
        out[PREFIX + f.name] = (value, docs[f.name], declared)
    return out


#: Every shadow key of the plant section: default, description, declared range (None: text).
KEYS: dict[str, tuple[Any, str, tuple[type, Any, Any] | None]] = _key_docs()


# --- noise levels -----------------------------------------------------------------------

#: The files of a ``timo calibrate`` output directory the shadow reads.
CALIBRATION_FILE = 'calibration.json'
CALIBRATED_MODEL_FILE = 'calibrated.yaml'


def calibration_file(path: str | Path) -> Path:
    """The ``calibration.json`` that ``path`` names: the file itself, or the one in a
    ``timo calibrate`` output directory (ValueError when that directory has none)."""
    path = Path(path)
    if path.is_dir():
        if not (path / CALIBRATION_FILE).is_file():
            raise ValueError(f'{path}: a directory without {CALIBRATION_FILE}: give the '
                             f'output directory of timo calibrate or a {CALIBRATION_FILE}')
        return path / CALIBRATION_FILE
    return path


def read_calibration(path: str | Path) -> dict[str, Any]:
    """The document of a ``calibration.json`` (or of the one in a ``timo calibrate`` output
    directory); ValueError naming the file and what is wrong."""
    path = calibration_file(path)
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f'{path}: no such calibration file') from None
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f'{path}: cannot be read ({error})') from None
    except json.JSONDecodeError as error:
        raise ValueError(f'{path}: not JSON ({error.msg} at line {error.lineno})') from None
    if not isinstance(document, dict):
        raise ValueError(f'{path}: not a calibration (a JSON object with "noise_sigma")')
    return document


#: How each reader of a calibration is told to accept a misfit (named in the refusal).
ACCEPT_MISFIT = f'timo shadow --accept-misfit, or {PREFIX}accept_misfit:=true for the node'


def misfit_refusal(document: Mapping[str, Any], path: str | Path) -> str | None:
    """The one-line refusal of a calibration marked ``"fit": "misfit"`` (naming the file, the
    channels with their factors and how to accept it), or None: ``"fit": "ok"``, or a
    calibration written before ``fit`` existed (read as before).  ValueError for a ``fit``
    that is neither."""
    fit = document.get('fit', 'ok')
    if fit == 'ok':
        return None
    if fit != 'misfit':
        raise ValueError(f'{path}: fit = {fit!r} is not known: must be \'ok\' or \'misfit\'')
    misfit = document.get('misfit')
    channels = ', '.join(
        f'{name} {factor:.3g}×' if isinstance(factor, (int, float)) else str(name)
        for name, factor in (misfit.items() if isinstance(misfit, dict) else ()))
    return (f'{path}: the calibration is marked "fit": "misfit" (residual RMS / data noise: '
            f'{channels or "channels not listed"}): its model does not explain the arm\'s data, '
            f'so a shadow on it would alarm on its own error; recalibrate, or accept it with '
            f'{ACCEPT_MISFIT}')


def read_calibration_noise(path: str | Path, accept_misfit: bool = False) -> dict[str, float]:
    """``noise_sigma`` of a ``calibration.json`` or of a ``timo calibrate`` output directory
    (issue 20's layout: channel name → σ in the channel's unit); ValueError naming the file
    and what is wrong, or (unless ``accept_misfit``) that it is marked misfit
    (:func:`misfit_refusal`)."""
    document = read_calibration(path)
    path = calibration_file(path)
    refusal = misfit_refusal(document, path)
    if refusal is not None and not accept_misfit:
        raise ValueError(refusal)
    sigma = document.get('noise_sigma')
    if not isinstance(sigma, dict):
        raise ValueError(f'{path}: has no "noise_sigma" object (channel name → σ)')
    out = {}
    for name in CHANNELS:
        value = sigma.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f'{path}: noise_sigma.{name} = {value!r}: every channel of '
                             f'{list(CHANNELS)} needs a number')
        out[name] = float(value)
    return out


def calibration_mismatches(document: Mapping[str, Any], params: PlantParameters,
                           run: RunSettings, sensor: SensorModel) -> list[str]:
    """The keys of a calibration's ``parameters`` (``timo_plant.<key>``: ``estimate``) whose
    value in the model is not the estimate, as ``'key = model value (calibration:
    estimate)'``: a shadow given a calibration's noise with another model than the one it
    calibrated.  Keys the shadow does not model (unknown names) are left out."""
    from timo_sim_node.core.realism import BIAS_KEYS, SENSOR_DELAY

    entries = document.get('parameters')
    out = []
    for qualified, entry in (entries.items() if isinstance(entries, dict) else ()):
        key = str(qualified).rpartition('.')[2]
        estimate = entry.get('estimate') if isinstance(entry, dict) else None
        if isinstance(estimate, bool) or not isinstance(estimate, (int, float)):
            continue
        if key in PlantParameters.__dataclass_fields__:
            value = getattr(params, key)
        elif key == 'disturbance_scale':
            value = run.disturbance_scale
        elif key in BIAS_KEYS:
            value = sensor.bias[BIAS_KEYS.index(key)]
        elif key == SENSOR_DELAY:
            value = sensor.delay
        else:
            continue
        if not math.isclose(float(value), float(estimate), rel_tol=1e-9, abs_tol=1e-15):
            out.append(f'{key} = {value!r} (calibration: {estimate!r})')
    return out


def check_calibrated_model(directory: str | Path, params: PlantParameters, run: RunSettings,
                           sensor: SensorModel) -> None:
    """A shadow given a ``timo calibrate`` output directory models that calibration: its
    plant and sensor must have the fitted values (those of the directory's
    ``calibrated.yaml``).  ValueError naming the first keys that differ and how to start it."""
    mismatches = calibration_mismatches(read_calibration(directory), params, run, sensor)
    if mismatches:
        shown = ', '.join(mismatches[:3]) + (f' and {len(mismatches) - 3} more'
                                             if len(mismatches) > 3 else '')
        raise ValueError(
            f'{PREFIX}calibration = {str(directory)!r}: the model is not this calibration\'s: '
            f'{shown}; a shadow of a calibration directory runs on its '
            f'{CALIBRATED_MODEL_FILE} (plant_node --params-file '
            f'{Path(directory) / CALIBRATED_MODEL_FILE}; timo shadow --calibration DIR without '
            f'--scenario), or give {CALIBRATION_FILE} itself for its noise alone')


def check_calibration(settings: ShadowSettings) -> None:
    """The settings' calibration can be used (readable, with a noise level per channel, not
    marked misfit unless accepted): the plant node checks this when ``shadow_calibration``
    or ``shadow_accept_misfit`` is set, so that a refusal keeps the running value.
    ValueError naming the file and why."""
    if settings.calibration:
        read_calibration_noise(settings.calibration, settings.accept_misfit)


def calibration_notes(settings: ShadowSettings, params: PlantParameters, run: RunSettings,
                      sensor: SensorModel) -> list[str]:
    """Notes (logged, and in ``shadow.json``) on a ``calibration.json`` given for its noise
    whose fitted values the model does not have (a directory refuses that instead), and on a
    calibration marked misfit that was accepted."""
    if not settings.calibration:
        return []
    document = read_calibration(settings.calibration)
    accepted = misfit_refusal(document, calibration_file(settings.calibration))
    notes = [] if accepted is None else [
        f'{calibration_file(settings.calibration)} is marked "fit": "misfit", used as '
        f'{PREFIX}accept_misfit asked: its model does not explain the arm\'s data']
    if Path(settings.calibration).is_dir():
        return notes
    mismatches = calibration_mismatches(read_calibration(settings.calibration), params, run,
                                        sensor)
    if not mismatches:
        return notes
    return notes + [f'the model is not the one {settings.calibration} calibrated ('
                    + ', '.join(mismatches[:3]) + (f' and {len(mismatches) - 3} more'
                                                   if len(mismatches) > 3 else '')
                    + '): only its noise_sigma is used']


def unused_options(options: Realism) -> list[str]:
    """What of a model's realism options the shadow does not use (logged, and noted in
    ``shadow.json``): the actuators (it follows the arm's applied inputs) and events (it
    models the healthy arm)."""
    notes = []
    if options.actuator.enabled:
        notes.append("the model's actuator limits and lags are not used: the shadow follows "
                     "the arm's applied inputs")
    if options.events:
        notes.append("the model's events are not used: the shadow models the healthy arm")
    return notes


def noise_levels(sensor: SensorModel, calibration: Mapping[str, float] | None = None
                 ) -> NDArray[np.float64]:
    """σ per channel (:data:`CHANNELS` order) for R: ``calibration`` (``noise_sigma``) when
    given, else the model's sensor, √(σ² + q²/12) (Gaussian noise and a uniform rounding
    error).  ValueError for a channel with no positive noise (its innovation could not be
    normalised, and the filter would take it as exact)."""
    if calibration is not None:
        sigma = np.array([calibration[name] for name in CHANNELS], dtype=np.float64)
        where = 'calibration noise_sigma.'
    else:
        sigma = np.sqrt(np.array(sensor.noise) ** 2 + np.array(sensor.quantisation) ** 2 / 12)
        where = 'noise_'
    bad = [name for name, s in zip(CHANNELS, sigma, strict=True)
           if not (math.isfinite(s) and s > 0.0)]
    if bad:
        raise ValueError(f'{where}{bad[0]} = {float(sigma[CHANNELS.index(bad[0])])!r}: the '
                         'shadow twin needs a noise level > 0 for every channel ('
                         + ', '.join(bad) + '); give calibration.json (shadow_calibration, '
                         '--calibration) or the noise_<q> keys of the sensor')
    return sigma


# --- the model: linear maps, Riccati equation, gain ---------------------------------------

def state_size(params: PlantParameters) -> int:
    """Size of the state vector (ω_1..N, φ_1..N, ẏ_1..N, φ̇_1..N[, θ, θ̇])."""
    return 4 * params.segments + (0 if params.hub_clamped else 2)


def pack_state(w, phi, v, phid, hub, clamped: bool) -> NDArray[np.float64]:
    """The state vector of the kernel's arrays (node 0, clamped, left out)."""
    parts = [w[1:], phi[1:], v[1:], phid[1:]] + ([] if clamped else [hub])
    return np.concatenate(parts)


def unpack_state(x: NDArray[np.float64], segments: int, hub_angle: float = 0.0
                 ) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The kernel's arrays (w, phi, v, phid, hub) of a state vector; a clamped hub (no θ in
    the vector) stays at ``hub_angle``."""
    n = segments
    arrays = [np.zeros(n + 1) for _ in range(4)]
    for block, array in enumerate(arrays):
        array[1:] = x[block * n:(block + 1) * n]
    hub = np.array(x[4 * n:4 * n + 2]) if x.size > 4 * n else np.array([hub_angle, 0.0])
    return (*arrays, hub)


@dataclass(frozen=True)
class ShadowModel:
    """The shadow's model and its steady-state Kalman filter (module docstring).

    :ivar transition: A, the one-period map of the state vector (kernel, zero input).
    :ivar observation: C (10, n), the boundary observers.
    :ivar boundary_inputs: (n, 3) response over one period to a unit tip force, hub torque,
        tip torque held.
    :ivar process_covariance: Q; ``measurement_covariance``: R = diag(σ²).
    :ivar prior_covariance: P of the Riccati equation (of x̂_{k|k−1}).
    :ivar innovation_covariance: S = C P Cᵀ + R.
    :ivar gain: L = P Cᵀ S⁻¹ (n, 10).
    """

    params: PlantParameters
    run: RunSettings
    settings: ShadowSettings
    bias: NDArray[np.float64]
    noise_sigma: NDArray[np.float64]
    transition: NDArray[np.float64] = field(repr=False)
    observation: NDArray[np.float64] = field(repr=False)
    boundary_inputs: NDArray[np.float64] = field(repr=False)
    process_covariance: NDArray[np.float64] = field(repr=False)
    measurement_covariance: NDArray[np.float64] = field(repr=False)
    prior_covariance: NDArray[np.float64] = field(repr=False)
    innovation_covariance: NDArray[np.float64] = field(repr=False)
    gain: NDArray[np.float64] = field(repr=False)

    @property
    def innovation_std(self) -> NDArray[np.float64]:
        """√S_ii per channel, in the channel's unit: the band of each residual."""
        return np.sqrt(np.diag(self.innovation_covariance))

    @property
    def error_radius(self) -> float:
        """Spectral radius of the corrected error map (I − L C) A (< 1: errors decay)."""
        n = self.transition.shape[0]
        error_map = (np.eye(n) - self.gain @ self.observation) @ self.transition
        return float(np.max(np.abs(np.linalg.eigvals(error_map))))

    def initial_state(self, stamp_ns: int, measurement: Sequence[float]) -> InitialState:
        """The start of the shadow at its first measurement (module docstring)."""
        if stamp_ns == 0:
            return self.run.initial_state(self.params)
        theta = float(measurement[layout.HUB_ANGLE]) - float(self.bias[layout.HUB_ANGLE])
        rate = float(measurement[layout.HUB_ANGLE_RATE]) - float(
            self.bias[layout.HUB_ANGLE_RATE])
        start = rest_state(self.params, theta)
        return InitialState(start.deflection, start.rotation, start.deflection_rate,
                            start.rotation_rate, theta, rate)

    @property
    def settle_rows(self) -> int:
        """Rows without test after each start: ``settle_time``."""
        return math.ceil(self.settings.settle_time / self.run.control_period - 1e-9)


#: Models built in this process, by what they are built from (a few: the Riccati solution
#: costs about a second, and an offline run or a test builds the same model several times).
_MODELS: dict[tuple, ShadowModel] = {}
_MODELS_KEPT = 8


def build_model(params: PlantParameters, run: RunSettings, sensor: SensorModel,
                settings: ShadowSettings, noise_sigma: NDArray[np.float64] | None = None
                ) -> ShadowModel:
    """The model and its gain (module docstring); ``noise_sigma`` default: the settings'
    calibration file, else the sensor's keys.  ValueError (naming the parameter) for a model
    the shadow cannot run: a grid above :data:`MAX_SHADOW_SEGMENTS`, a sensor delay, no
    noise on a channel, a Riccati equation without a stabilising solution, a calibration
    directory (``shadow_calibration`` naming ``timo calibrate``'s output) whose fitted values
    the model does not have (:func:`check_calibrated_model`).  The same inputs
    give the same model object (kept for the last few: do not change its arrays)."""
    if params.segments > MAX_SHADOW_SEGMENTS:
        raise ValueError(f'segments = {params.segments} is out of range for the shadow twin: '
                         f'must be 2 to {MAX_SHADOW_SEGMENTS} (its Riccati equation is solved '
                         'densely, O(N³))')
    if sensor.delay:
        raise ValueError(f'sensor_delay = {sensor.delay} is not modelled by the shadow twin: '
                         'it compares each measurement with the prediction of its own stamp '
                         '(0 only)')
    if noise_sigma is None:
        calibration = None
        if settings.calibration:
            calibration = read_calibration_noise(settings.calibration, settings.accept_misfit)
            if Path(settings.calibration).is_dir():
                check_calibrated_model(settings.calibration, params, run, sensor)
        noise_sigma = noise_levels(sensor, calibration)
    key = (params, run, sensor.bias, dataclasses.replace(settings, calibration=''),
           tuple(np.asarray(noise_sigma, dtype=float)))
    model = _MODELS.get(key)
    if model is None:
        model = _solve(params, run, sensor, settings, np.asarray(noise_sigma, dtype=float))
        if len(_MODELS) >= _MODELS_KEPT:
            _MODELS.pop(next(iter(_MODELS)))
        _MODELS[key] = model
    return model


def _solve(params: PlantParameters, run: RunSettings, sensor: SensorModel,
           settings: ShadowSettings, noise_sigma: NDArray[np.float64]) -> ShadowModel:
    """:func:`build_model` without the cache: the linear maps, Q, R, the Riccati equation."""
    plant = Plant(params, run.initial_state(params), 'zero')
    n = state_size(params)
    steps = run.steps_per_period
    zero_forcing = np.zeros((steps + 1, 3))

    def advanced(x: NDArray, forcing: NDArray) -> NDArray:
        w, phi, v, phid, hub = unpack_state(x, params.segments)
        plant._advance(w, phi, v, phid, hub, plant.z, plant._inv_m, plant._inv_j,
                       plant._inv_hub, plant._dz, params.bending_stiffness,
                       params.shear_stiffness, params.hub_clamped, params.time_step,
                       np.zeros(3), forcing, np.zeros((2, plant.z.size)))
        return pack_state(w, phi, v, phid, hub, params.hub_clamped)

    def measured(x: NDArray) -> NDArray:
        w, phi, v, phid, hub = unpack_state(x, params.segments)
        out = np.zeros(layout.MEASUREMENT_SIZE)
        measure_into(w, phi, v, phid, hub, plant.z, plant._dz, out)
        return out

    unit = np.eye(n)
    a = np.column_stack([advanced(unit[i], zero_forcing) for i in range(n)])
    c = np.column_stack([measured(unit[i]) for i in range(n)])
    # (u, γ1, γ2) held: the kernel's forcing columns are (d1 + u, d2 + γ2, d3 + γ1)
    columns = (0, 2, 1)
    b = np.column_stack([advanced(np.zeros(n), np.tile(np.eye(3)[columns[i]], (steps + 1, 1)))
                         for i in range(3)])
    s = settings
    q = b @ np.diag([s.tip_force_noise ** 2, s.hub_torque_noise ** 2,
                     s.tip_torque_noise ** 2]) @ b.T
    # distributed loads: impulses Tc · σ · (cell length) on each node's ẏ and φ̇
    m, j = lumped_masses(params)
    cell = np.full(params.segments, plant._dz)
    cell[-1] *= 0.5
    tc = run.control_period
    nn = params.segments
    diagonal = np.zeros(n)
    diagonal[2 * nn:3 * nn] = (tc * s.distributed_force_noise * cell / m[1:]) ** 2
    diagonal[3 * nn:4 * nn] = (tc * s.distributed_moment_noise * cell / j[1:]) ** 2
    q = q + np.diag(diagonal)
    r = np.diag(noise_sigma ** 2)
    from scipy.linalg import solve_discrete_are
    try:
        p = solve_discrete_are(a.T, c.T, q, r)
    except (np.linalg.LinAlgError, ValueError) as error:
        raise ValueError(f'the shadow filter has no steady state for this model and noise '
                         f'({error}): raise the shadow_*_noise keys') from None
    p = 0.5 * (p + p.T)
    innovation = c @ p @ c.T + r
    gain = p @ c.T @ np.linalg.inv(innovation)
    if not (np.all(np.isfinite(gain)) and np.all(np.isfinite(innovation))):
        raise ValueError('the shadow filter has no steady state for this model and noise: '
                         'raise the shadow_*_noise keys')
    return ShadowModel(params=params, run=run, settings=settings,
                       bias=np.array(sensor.bias, dtype=np.float64),
                       noise_sigma=np.asarray(noise_sigma, dtype=np.float64),
                       transition=a, observation=c, boundary_inputs=b, process_covariance=q,
                       measurement_covariance=r, prior_covariance=p,
                       innovation_covariance=innovation, gain=gain)


# --- running -------------------------------------------------------------------------------

def step_of_stamp(stamp_ns: int, time_step: float) -> int:
    """The plant step k of a stamp round(k Δt 1e9) (the twin's stamps); ValueError when the
    stamp is not on the model's step."""
    k = round(stamp_ns / (time_step * 1e9))
    if round(k * time_step * 1e9) != stamp_ns:
        raise ValueError(f'stamp {stamp_ns} ns is not a whole number of time_step = '
                         f'{time_step!r} s: the model and the arm step differently')
    return k


def disturbance_samples(run: RunSettings, first_step: int, count: int) -> NDArray[np.float64]:
    """d(t) at the plant steps first_step … first_step + count − 1, (count, 3): the times
    (k + i) Δt the arm's ``Plant.advance`` samples, so the values are the arm's bits."""
    times = (first_step + np.arange(count)) * run.time_step
    return np.ascontiguousarray(run.disturbance_function()(times), dtype=np.float64)


@dataclass
class ShadowOutputs:
    """Per-row outputs of the shadow (R rows): ``predicted``, ``residual`` (measured −
    predicted, channel units), ``normalised`` (ν/√S_ii), ``cusum`` (R, 10); ``nis`` (R,);
    ``levels`` (R, 10) int64 (:data:`OK`, :data:`WARN`, :data:`ERROR`)."""

    predicted: NDArray[np.float64]
    residual: NDArray[np.float64]
    normalised: NDArray[np.float64]
    nis: NDArray[np.float64]
    cusum: NDArray[np.float64]
    levels: NDArray[np.int64]

    @classmethod
    def empty(cls, rows: int) -> ShadowOutputs:
        size = layout.MEASUREMENT_SIZE
        nan = np.full((rows, size), np.nan)
        return cls(nan.copy(), nan.copy(), nan.copy(), np.full(rows, np.nan), nan.copy(),
                   np.zeros((rows, size), dtype=np.int64))


class ShadowFilter:
    """The running shadow: the model's state, the CUSUMs and levels, and one call that
    advances them over rows (the node's one row, or a whole recording).

    :param model: :func:`build_model`.
    :param first_order: per input (u, γ1, γ2), first-order hold between samples (else zero
        order); one bool for all three.
    :param backend: ``'numba'`` (:func:`~.shadow_compiled.shadow_rows`) or ``'numpy'``
        (:func:`shadow_rows_reference`).
    """

    def __init__(self, model: ShadowModel, first_order: bool | Sequence[bool],
                 backend: str = 'numba') -> None:
        if backend not in ('numba', 'numpy'):
            raise ValueError(f"backend = {backend!r} is not known: must be 'numba' or 'numpy'")
        self.model = model
        #: (3,) bool, per input: first-order hold (the node may switch one on mid-stream)
        self.first_order_inputs = np.array(
            [bool(first_order)] * 3 if isinstance(first_order, (bool, np.bool_))
            else [bool(f) for f in first_order], dtype=np.bool_)
        if self.first_order_inputs.shape != (3,):
            raise ValueError(f'first_order = {first_order!r}: one flag per input (3)')
        self.backend = backend
        p = model.params
        self._plant = Plant(p, model.run.initial_state(p), 'zero', backend=backend)
        self._inv_std = 1.0 / model.innovation_std
        self._s_inv = np.linalg.inv(model.innovation_covariance)
        self._use = np.array(model.settings.tested_channels())
        self._function = shadow_rows_reference if backend == 'numpy' else _compiled()
        self.g = np.zeros(layout.MEASUREMENT_SIZE)
        self.level = np.zeros(layout.MEASUREMENT_SIZE, dtype=np.int64)
        self.started = False

    @property
    def first_order(self) -> bool:
        """Whether any input is held first order (a row then needs its own input)."""
        return bool(self.first_order_inputs.any())

    @property
    def state(self) -> tuple[NDArray, ...]:
        """The model's state arrays (w, phi, v, phid, hub), as the kernel holds them."""
        plant = self._plant
        return plant.w, plant.phi, plant.v, plant.phid, plant.hub

    def start(self, stamp_ns: int, measurement: Sequence[float]) -> None:
        """Start (or restart) at the first measurement: the state of
        :meth:`ShadowModel.initial_state`, CUSUMs at 0, levels OK."""
        self._plant.reset(self.model.initial_state(stamp_ns, measurement))
        self.g[:] = 0.0
        self.level[:] = OK
        self.started = True

    def rows(self, measurement: NDArray, inputs: NDArray, dist: NDArray, k_start: int,
             k_end: int, predict_first: bool, alarm_from: int, out: ShadowOutputs) -> None:
        """Advance over rows ``k_start`` … ``k_end − 1`` of ``measurement`` (R, 10) and
        ``inputs`` (R, 3) (see :mod:`.shadow_compiled` for ``dist`` and ``predict_first``),
        testing from row ``alarm_from``; outputs into ``out``'s rows."""
        m, plant = self.model, self._plant
        p = m.params
        s = m.settings
        self._function(plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z, plant._inv_m,
                 plant._inv_j, plant._inv_hub, plant._dz, p.bending_stiffness,
                 p.shear_stiffness, p.hub_clamped, p.time_step, m.run.steps_per_period,
                 m.gain, m.bias, self._inv_std, self._s_inv, self._use, s.cusum_offset,
                 s.warn_threshold, s.error_threshold, s.ceiling, self.first_order_inputs,
                 measurement, inputs, dist, k_start, k_end, predict_first, alarm_from, self.g,
                 self.level, out.predicted, out.residual, out.normalised, out.nis, out.cusum,
                 out.levels)


def _compiled():
    from timo_sim_node.core.shadow_compiled import shadow_rows
    return shadow_rows


def warm_up() -> None:
    """Load (or compile) the compiled rows now, on a throw-away two-row run."""
    from timo_sim_node.core.shadow_compiled import shadow_rows

    params = PlantParameters(segments=3)
    plant = Plant(params, rest_state(params), 'zero')
    size = state_size(params)
    out = ShadowOutputs.empty(2)
    shadow_rows(plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z, plant._inv_m,
                plant._inv_j, plant._inv_hub, plant._dz, 1.0, 1.0, False, 5e-4, 1,
                np.zeros((size, 10)), np.zeros(10), np.ones(10), np.eye(10),
                np.ones(10, dtype=np.bool_), 1.0, 1.0, 2.0, 4.0, np.ones(3, dtype=np.bool_),
                np.zeros((2, 10)),
                np.zeros((2, 3)), np.zeros((2, 3)), 1, 2, True, 0, np.zeros(10),
                np.zeros(10, dtype=np.int64), out.predicted, out.residual, out.normalised,
                out.nis, out.cusum, out.levels)


def shadow_rows_reference(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                          clamped, dt, steps, gain, bias, inv_std, s_inv, use, offset, warn,
                          error, ceiling, first_order, measurement, inputs, dist, k_start,
                          k_end, predict_first, alarm_from, g, level, predicted, residual,
                          normalised, nis, cusum, levels) -> int:
    """The numpy reference of :func:`~.shadow_compiled.shadow_rows` (same arguments, same
    steps: predict with :func:`timo_sim_node.core.reference.advance`, compare, CUSUM,
    correct), written with whole-array operations."""
    n = w.size - 1
    base = k_start - 1 if predict_first else k_start
    frac = np.arange(steps + 1) / steps
    for k in range(k_start, k_end):
        if k > k_start or predict_first:
            first = (k - 1 - base) * steps
            previous, current = inputs[k - 1], inputs[k]
            # per input: linear from a_{k-1} to a_k (first order), else a_{k-1} held
            ramp = previous[None, :] * (1.0 - frac)[:, None] + current[None, :] * frac[:, None]
            applied = np.where(np.asarray(first_order)[None, :], ramp,
                               np.tile(previous, (steps + 1, 1)))
            # (u, γ1, γ2) into the disturbance columns (d1 + u, d2 + γ2, d3 + γ1)
            forcing = dist[first:first + steps + 1] + applied[:, [0, 2, 1]]
            reference.advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending,
                              shear, clamped, dt, np.zeros(3), forcing)
        y_hat = np.empty(layout.MEASUREMENT_SIZE)
        measure_into.py_func(w, phi, v, phid, hub, z, dz, y_hat)
        y_hat += bias
        nu = measurement[k] - y_hat
        predicted[k], residual[k], normalised[k] = y_hat, nu, nu * inv_std
        nis[k] = nu @ s_inv @ nu
        if k >= alarm_from:
            g[use] = np.clip(g[use] + normalised[k, use] ** 2 - offset, 0.0, ceiling)
            level[use & (g >= error)] = ERROR
            level[use & (g >= warn) & (g < error) & (level < WARN)] = WARN
            level[use & (g == 0.0)] = OK
        cusum[k], levels[k] = g, level
        delta = gain @ nu
        w[1:] += delta[:n]
        phi[1:] += delta[n:2 * n]
        v[1:] += delta[2 * n:3 * n]
        phid[1:] += delta[3 * n:4 * n]
        if not clamped:
            hub += delta[4 * n:]
    return k_end




# --- whole recordings and message streams ---------------------------------------------------

@dataclass(frozen=True)
class Alarm:
    """A channel's level rising at ``t`` (s): ``level`` 'WARN' or 'ERROR'."""

    t: float
    level: str
    channel: str

    def to_dict(self) -> dict[str, Any]:
        return {'t': self.t, 'level': self.level, 'channel': self.channel}


def rises(previous: NDArray[np.int64], current: NDArray[np.int64], t: float) -> list[Alarm]:
    """The alarms of one row: each channel whose level went up from ``previous``."""
    if not (current > previous).any():
        return []
    return [Alarm(t, LEVEL_NAMES[int(current[i])], CHANNELS[i])
            for i in np.flatnonzero(current > previous)]


def first_order_inputs(settings: ShadowSettings, hold: input_hold.InputHold
                       ) -> tuple[bool, bool, bool]:
    """Per input (u, γ1, γ2), whether the shadow holds it first order: ``input_hold``
    'zero_order' or 'first_order' for all three, or on 'auto' the rule every replay reads
    (:mod:`timo_sim_node.core.input_hold`): what it holds is held zero order (a command; an
    applied input the commands explain; one the plant announced held), what it samples is
    held first order (a lag's output, a measured actuator signal)."""
    if settings.input_hold == 'auto':
        return tuple(not h for h in hold.held)
    return (settings.input_hold == 'first_order',) * 3


def hold_name(first_order: Sequence[bool]) -> str:
    """'zero_order', 'first_order' (every input) or 'per_input'."""
    flags = [bool(f) for f in first_order]
    return 'first_order' if all(flags) else 'zero_order' if not any(flags) else 'per_input'


def hold_per_input(first_order: Sequence[bool]) -> dict[str, str]:
    """Input name (``layout.COMMAND_FIELDS``) → 'zero_order' or 'first_order'."""
    return {name: 'first_order' if f else 'zero_order'
            for name, f in zip(layout.COMMAND_FIELDS, first_order, strict=True)}


@dataclass
class ShadowRun:
    """A recording run through the shadow (:func:`run_shadow`).

    :ivar t: (R,) s, the measurement stamps; ``outputs``: :class:`ShadowOutputs` (rows the
        shadow could not run, without a measurement or an input, stay NaN).
    :ivar tested: (R,) bool, the rows the test ran on (after each start's settle time).
    :ivar segments: (first row, last row) of each stretch run without a gap.
    :ivar alarms: every channel's level rise, in time order.
    """

    model: ShadowModel
    source: str
    #: per input, held first order (else zero order), and why (``hold.reasons``)
    first_order_inputs: tuple[bool, bool, bool]
    hold: input_hold.InputHold
    t: NDArray[np.float64]
    outputs: ShadowOutputs
    tested: NDArray[np.bool_]
    segments: list[tuple[int, int]]
    alarms: list[Alarm]

    @property
    def first_order(self) -> bool:
        """Whether any input was held first order."""
        return any(self.first_order_inputs)

    @property
    def first_alarm_t(self) -> float | None:
        return self.alarms[0].t if self.alarms else None

    def residual_rms(self) -> dict[str, float | None]:
        """RMS of measured − predicted per channel over the tested rows (channel units)."""
        rows = self.outputs.residual[self.tested]
        return {name: (float(np.sqrt(np.mean(rows[:, i] ** 2))) if rows.size else None)
                for i, name in enumerate(CHANNELS)}

    def summary(self) -> dict[str, Any]:
        """The content of ``shadow.json`` (issue 20's keys first, then what produced them)."""
        s = self.model.settings
        return {
            'first_alarm_t': self.first_alarm_t,
            'alarms': [a.to_dict() for a in self.alarms],
            'residual_rms': self.residual_rms(),
            'rows': int(self.t.size),
            'rows_run': int(sum(e - b + 1 for b, e in self.segments)),
            'rows_tested': int(np.count_nonzero(self.tested)),
            't_start': float(self.t[0]) if self.t.size else None,
            't_end': float(self.t[-1]) if self.t.size else None,
            'segments': [[float(self.t[b]), float(self.t[e])] for b, e in self.segments],
            'input_source': self.source,
            'input_hold': hold_name(self.first_order_inputs),
            'input_hold_per_input': hold_per_input(self.first_order_inputs),
            'input_hold_reasons': dict(zip(layout.COMMAND_FIELDS, self.hold.reasons,
                                           strict=True)),
            'noise_sigma': dict(zip(CHANNELS, map(float, self.model.noise_sigma), strict=True)),
            'innovation_std': dict(zip(CHANNELS, map(float, self.model.innovation_std),
                                       strict=True)),
            'cusum': {'variance_ratio': s.variance_ratio, 'offset': s.cusum_offset,
                      'warn_threshold': s.warn_threshold,
                      'error_threshold': s.error_threshold, 'settle_time': s.settle_time,
                      'channels': [n for n, on in zip(CHANNELS, s.tested_channels(),
                                                      strict=True) if on]},
        }


def run_shadow(model: ShadowModel, stamps_ns: NDArray[np.int64], measurement: NDArray,
               inputs: NDArray, source: str, backend: str = 'numba',
               hold: input_hold.InputHold | None = None) -> ShadowRun:
    """Run a recording through the shadow: each stretch of rows without a gap (consecutive
    stamps one control period apart, finite measurements and the inputs the rows need) in
    one call of :meth:`ShadowFilter.rows`, from a start (:meth:`ShadowModel.initial_state`).

    :param stamps_ns: (R,) the measurements' stamps; ``measurement`` (R, 10); ``inputs``
        (R, 3) the inputs applied from each stamp on (NaN where there is none).
    :param source: 'applied_command' or 'command' (what ``inputs`` are).
    :param hold: how the inputs are held (:func:`timo_sim_node.core.input_hold.input_hold`
        of the recording; default: that rule without other evidence: commands held, applied
        inputs sampled); :func:`first_order_inputs` reads it.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    measurement = np.ascontiguousarray(measurement, dtype=np.float64)
    inputs = np.ascontiguousarray(inputs, dtype=np.float64)
    rows = stamps.size
    if hold is None:
        hold = input_hold.input_hold(source)
    per_input = first_order_inputs(model.settings, hold)
    first_order = any(per_input)
    shadow = ShadowFilter(model, per_input, backend=backend)
    out = ShadowOutputs.empty(rows)
    tested = np.zeros(rows, dtype=bool)
    period_ns = round(model.run.control_period * 1e9)
    steps = model.run.steps_per_period
    finite_y = np.all(np.isfinite(measurement), axis=1)
    finite_a = np.all(np.isfinite(inputs), axis=1)
    segments: list[tuple[int, int]] = []
    alarms: list[Alarm] = []
    k = 0
    while k < rows:
        if not finite_y[k] or (first_order and not finite_a[k]):
            k += 1
            continue
        end = k
        while (end + 1 < rows and stamps[end + 1] - stamps[end] == period_ns
               and finite_y[end + 1] and finite_a[end]
               and (finite_a[end + 1] or not first_order)):
            end += 1
        count = end - k + 1
        shadow.start(int(stamps[k]), measurement[k])
        dist = disturbance_samples(model.run, step_of_stamp(int(stamps[k]), model.run.time_step),
                                   (count - 1) * steps + 1)
        settle = model.settle_rows
        view = ShadowOutputs(*(getattr(out, f.name)[k:end + 1] for f in fields(ShadowOutputs)))
        shadow.rows(measurement[k:end + 1], inputs[k:end + 1], dist, 0, count, False, settle,
                    view)
        tested[k + settle:end + 1] = True
        levels = view.levels
        previous = np.zeros(layout.MEASUREMENT_SIZE, dtype=np.int64)
        for row in np.flatnonzero(np.any(levels != np.vstack([previous, levels[:-1]]), axis=1)):
            before = previous if row == 0 else levels[row - 1]
            alarms.extend(rises(before, levels[row], float(stamps[k + row]) / 1e9))
        segments.append((k, end))
        k = end + 1
    return ShadowRun(model=model, source=source, first_order_inputs=per_input, hold=hold,
                     t=stamps / 1e9,
                     outputs=out, tested=tested, segments=segments, alarms=alarms)


#: A row still missing after this many later measurements arrived is a gap: the stream
#: restarts at the next complete row (the arm's writers keep 0.5 s, CONTROL_QOS).
GAP_ROWS = 200
#: Rows of disturbance samples the stream computes at a time (one numpy call for 0.5 s).
DIST_BLOCK = 1000
#: Inputs kept per source before the old ones are forgotten.
PRUNE_AT = 64
#: Commands the online hold rule remembers (a stale command held is one of these).
COMMAND_MEMORY = 2000


@dataclass
class Row:
    """One row the stream ran: its stamp, the outputs (10,) and the alarms it raised."""

    stamp_ns: int
    predicted: NDArray[np.float64]
    residual: NDArray[np.float64]
    normalised: NDArray[np.float64]
    nis: float
    cusum: NDArray[np.float64]
    levels: NDArray[np.int64]
    alarms: list[Alarm]


class ShadowStream:
    """The shadow fed message by message (what the node does): measurements and inputs are
    buffered by stamp and each row runs as soon as what it needs is there (its measurement,
    the previous input, and with a first-order hold its own input), in stamp order, through
    the same :meth:`ShadowFilter.rows` as :func:`run_shadow`, so both give the same numbers
    for the same messages.

    A re-sent measurement (a stamp already run) is dropped; a measurement of t = 0 after
    later ones (the arm was reset) restarts the stream; a row still missing after
    :data:`GAP_ROWS` later measurements restarts it at the next complete row (``restarts``).
    With ``input_source`` 'auto' the inputs are the arm's applied_command once one arrived,
    else its command once a command for a later stamp than the first measurement arrived
    without any applied_command (the arm publishes applied_command k before measurement k+1,
    which the command k+1 answers).

    The hold (``input_hold`` 'auto'; the rule of :mod:`timo_sim_node.core.input_hold`, read
    as the messages come): commands are held zero order.  Applied inputs beside commands (the
    node reads both) start held, and row k then waits for a_k and for c_k (or for y_{k+1}:
    a real-time arm may leave y_k unanswered), so that a_k is judged before the row runs: an
    input whose a_k is not one a plant holding commands applies (c_k, ±the largest |a| so
    far where |c_k| reaches it, one of the last :data:`COMMAND_MEMORY` commands, a_{k−1}, 0:
    :func:`~timo_sim_node.core.input_hold.held_inputs`; a value at that largest |a| waits
    for a_{k+1}, saturated only if a_{k+1} does not exceed it) is held first order from row k on
    (``hold_changes``; the node logs each once).  For the same messages this is the hold
    ``timo shadow`` finds over the whole bag, from the first unexplained value on (an arm
    that lags an input from t = 0 gives the same numbers; one whose first unexplained value
    comes late ran its earlier rows zero order).  Applied inputs without any command when the
    filter starts: first order (the node does not read the arm's announcement).
    """

    def __init__(self, model: ShadowModel, backend: str = 'numba') -> None:
        self.model = model
        self.backend = backend
        self.source: str | None = (None if model.settings.input_source == 'auto'
                                   else model.settings.input_source)
        self.shadow: ShadowFilter | None = None
        self._measurements: dict[int, NDArray] = {}
        self._inputs: dict[str, dict[int, NDArray]] = {'applied_command': {}, 'command': {}}
        self._period = round(model.run.control_period * 1e9)
        self._steps = model.run.steps_per_period
        self._expected: int | None = None          # stamp of the next row
        self._rows_since_start = 0
        self._settle = 0
        self._levels = np.zeros(layout.MEASUREMENT_SIZE, dtype=np.int64)
        self._m2 = np.zeros((2, layout.MEASUREMENT_SIZE))
        self._a2 = np.zeros((2, 3))
        self._out = ShadowOutputs.empty(2)
        self._dist = np.zeros((0, 3))                # disturbance samples from step _dist_from
        self._dist_from = 0
        self.rows_run = 0
        self.restarts = 0
        self.dropped = 0
        self.alarms: list[Alarm] = []
        #: How the inputs are held (set when the filter starts) and the per-input switches to
        #: first order of the online rule: (stamp ns, input name), in order.
        self.hold: input_hold.InputHold | None = None
        self.hold_changes: list[tuple[int, str]] = []
        self._judging = False                        # applied inputs judged row by row
        self._bound = np.zeros(3)                    # largest |a| so far, per input
        self._recent: collections.deque = collections.deque(maxlen=COMMAND_MEMORY)

    @property
    def levels(self) -> NDArray[np.int64]:
        """Every channel's level now."""
        return self._levels

    def add_measurement(self, stamp_ns: int, measurement: Sequence[float]) -> None:
        if self._expected is not None and stamp_ns < self._expected:
            if stamp_ns == 0 and self._expected > self._period:
                self._restart()                          # the arm was reset
            else:
                self.dropped += 1                        # a re-send of a row already run
                return
        self._measurements[stamp_ns] = np.asarray(measurement, dtype=np.float64)

    def add_input(self, source: str, stamp_ns: int, values: Sequence[float]) -> None:
        """An input (u, γ1, γ2) of ``source`` 'applied_command' or 'command'."""
        array = self._inputs[source][stamp_ns] = np.asarray(values, dtype=np.float64)
        if source == 'command':
            self._recent.append((stamp_ns, array))
        if self.source is None:
            if source == 'applied_command':
                self.source = source
            elif self._measurements and stamp_ns > min(self._measurements):
                self.source = 'command'

    def _new_filter(self) -> ShadowFilter:
        """The filter, with the hold the messages so far allow (class docstring)."""
        settings = self.model.settings
        if self.source == 'command':
            self.hold = input_hold.input_hold(input_hold.COMMAND)
        elif self._inputs['command']:
            # held until a value says otherwise; judged row by row
            self.hold = input_hold.InputHold(input_hold.APPLIED_COMMAND, (True,) * 3,
                                             (input_hold.REASON_EXPLAINED,) * 3)
            self._judging = settings.input_hold == 'auto'
        else:
            self.hold = input_hold.input_hold(input_hold.APPLIED_COMMAND)
        return ShadowFilter(self.model, first_order_inputs(settings, self.hold), self.backend)

    def _explained(self, stamp: int, i: int, value: float) -> bool | None:
        """Whether applied value ``value`` of input ``i`` at ``stamp`` is one a plant holding
        commands applies (the per-value test of ``input_hold.held_inputs``, online), or None
        while that needs the next applied value: a value at the largest |a| so far with
        |c_k| beyond it is saturated only if the next one does not exceed it (a lag's output
        climbing towards a large command is also the largest so far)."""
        applied = self._inputs['applied_command']
        command = self._inputs['command'].get(stamp)
        c = np.nan if command is None else float(command[i])
        previous = applied.get(stamp - self._period)
        if (value == c or value == 0.0
                or (previous is not None and value == float(previous[i]))
                or any(value == float(v[i]) for s, v in self._recent if s < stamp)):
            return True
        bound = max(self._bound[i], abs(value))
        if abs(value) == bound and abs(c) >= bound:
            following = applied.get(stamp + self._period)
            if following is None:
                return None
            return abs(float(following[i])) <= bound
        return False

    def _judge(self, stamp: int) -> bool:
        """Before row ``stamp`` runs: switch each held input whose a_k is not explained to
        first order (from this row on); False (nothing changed) while a value needs the
        next one to be judged."""
        shadow = self.shadow
        value = self._inputs['applied_command'][stamp]
        verdicts = [True if shadow.first_order_inputs[i]
                    else self._explained(stamp, i, float(value[i])) for i in range(3)]
        if any(v is None for v in verdicts):
            return False
        self._bound = np.maximum(self._bound, np.abs(value))
        for i in range(3):
            if verdicts[i]:
                continue
            shadow.first_order_inputs[i] = True
            self.hold_changes.append((stamp, layout.COMMAND_FIELDS[i]))
            held = list(self.hold.held)
            reasons = list(self.hold.reasons)
            held[i], reasons[i] = False, input_hold.REASON_UNEXPLAINED
            self.hold = input_hold.InputHold(self.hold.source, tuple(held), tuple(reasons))
        if not any(self.hold.held):
            self._judging = False
        return True

    def _judgeable(self, stamp: int) -> bool:
        """Whether a_k of ``stamp`` can be judged: it is here, and c_k or y_{k+1} is."""
        return (stamp in self._inputs['applied_command']
                and (stamp in self._inputs['command']
                     or stamp + self._period in self._measurements))

    def poll(self) -> list[Row]:
        """Run every row that can run now; return them in stamp order."""
        if self.source is None:
            return []
        if self.shadow is None:
            self.shadow = self._new_filter()
        done: list[Row] = []
        inputs = self._inputs[self.source]
        while True:
            first_order = self.shadow.first_order or self._judging
            if self._expected is None:
                if not self._measurements:
                    break
                stamp = min(self._measurements)
                if ((first_order and stamp not in inputs)
                        or (self._judging and not (self._judgeable(stamp)
                                                   and self._judge(stamp)))):
                    if not self._gap(stamp):
                        break
                    self._measurements.pop(stamp)
                    continue
                done.append(self._start(stamp))
                continue
            stamp = self._expected
            ready = (stamp in self._measurements and stamp - self._period in inputs
                     and (not first_order or stamp in inputs)
                     and (not self._judging or (self._judgeable(stamp)
                                                and self._judge(stamp))))
            if not ready:
                if self._gap(stamp):
                    self.restarts += 1
                    self._expected = None
                    self._measurements = {s: y for s, y in self._measurements.items()
                                          if s > stamp}
                    continue
                break
            done.append(self._row(stamp))
        self._prune()
        return done

    def _gap(self, stamp: int) -> bool:
        """Whether the row of ``stamp`` is given up: GAP_ROWS later measurements are here."""
        return sum(1 for s in self._measurements if s > stamp) >= GAP_ROWS

    def _restart(self) -> None:
        self._expected = None
        self._measurements.clear()
        for table in self._inputs.values():
            table.clear()
        self._recent.clear()
        self.restarts += 1

    def _start(self, stamp: int) -> Row:
        shadow = self.shadow
        y = self._measurements.pop(stamp)
        shadow.start(stamp, y)
        self._settle = self.model.settle_rows
        self._rows_since_start = 0
        self._levels = np.zeros(layout.MEASUREMENT_SIZE, dtype=np.int64)
        self._m2[0] = y
        self._a2[0] = 0.0
        shadow.rows(self._m2, self._a2, self._a2, 0, 1, False, self._alarm_from(0), self._out)
        return self._finish(stamp, 0)

    def _row(self, stamp: int) -> Row:
        shadow = self.shadow
        inputs = self._inputs[self.source]
        self._m2[1] = self._measurements.pop(stamp)
        self._a2[0] = inputs[stamp - self._period]
        self._a2[1] = inputs.get(stamp, self._a2[0])
        step = step_of_stamp(stamp, self.model.run.time_step)
        shadow.rows(self._m2, self._a2, self._disturbance(step - self._steps), 1, 2, True,
                    self._alarm_from(1), self._out)
        return self._finish(stamp, 1)

    def _disturbance(self, first: int) -> NDArray[np.float64]:
        """d at steps first … first + steps, from blocks of DIST_BLOCK rows (elementwise the
        values :func:`disturbance_samples` gives for any span, so the bits of one call)."""
        offset = first - self._dist_from
        if offset < 0 or offset + self._steps + 1 > self._dist.shape[0]:
            self._dist_from, offset = first, 0
            self._dist = disturbance_samples(self.model.run, first,
                                             DIST_BLOCK * self._steps + 1)
        return self._dist[offset:offset + self._steps + 1]

    def _alarm_from(self, row: int) -> int:
        """The row index from which :meth:`ShadowFilter.rows` tests: this row, or never."""
        return row if self._rows_since_start >= self._settle else row + 1

    def _finish(self, stamp: int, row: int) -> Row:
        out = self._out
        levels = out.levels[row].copy()
        alarms = rises(self._levels, levels, stamp / 1e9)
        self._levels = levels
        self.alarms.extend(alarms)
        self._rows_since_start += 1
        self.rows_run += 1
        self._expected = stamp + self._period
        return Row(stamp, out.predicted[row].copy(), out.residual[row].copy(),
                   out.normalised[row].copy(), float(out.nis[row]), out.cusum[row].copy(),
                   levels, alarms)

    def _prune(self) -> None:
        """Forget inputs older than the previous row's (measurements are popped as run), once
        a table holds PRUNE_AT of them."""
        if self._expected is None or max(map(len, self._inputs.values())) < PRUNE_AT:
            return
        keep = self._expected - self._period
        for table in self._inputs.values():
            for s in [s for s in table if s < keep]:
                del table[s]


__all__ = ['CHANNELS', 'ERROR', 'INPUT_HOLDS', 'INPUT_SOURCES', 'KEYS', 'LEVEL_NAMES',
           'MAX_SHADOW_SEGMENTS', 'OK', 'WARN', 'Alarm', 'Row', 'ShadowFilter', 'ShadowModel',
           'ShadowOutputs', 'ShadowRun', 'ShadowSettings', 'ShadowStream', 'build_model',
           'calibration_file', 'calibration_mismatches', 'calibration_notes',
           'check_calibrated_model', 'disturbance_samples', 'first_order_inputs', 'hold_name',
           'hold_per_input', 'noise_levels',
           'read_calibration', 'read_calibration_noise',
           'run_shadow', 'shadow_rows_reference', 'step_of_stamp', 'unused_options']
