"""How a recorded input is replayed between its samples: the one rule that ``timo calibrate``,
``timo shadow`` and the shadow node read (no ROS import).

A plant holds its command over the control period: the command answering y_k (eqs. 11-13,
stamped t_k) is applied from t_k to t_k + Tc, through saturation and, in real time, held
while no newer command has arrived.  So:

- **command**: always held (zero-order hold), whatever else the bag has.
- **applied_command** beside a command: per input, held when every applied value is one a
  plant holding commands applies (:func:`held_inputs`); sampled otherwise (a lag's output
  or a measured actuator signal: linear between the instants, as the plant takes a lagged
  input at its step ends).
- **applied_command** alone: how the plant said it applies them (``announced``: the twin's
  plant announces it in its status, and the recorder writes it into the bag's metadata), else
  sampled, and the reason says so (the conservative reading of a measured actuator output).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: The two input topics (timo_msgs_py.topics.COMMAND / APPLIED_COMMAND; repeated here because
#: this core imports no ROS package).
COMMAND = 'command'
APPLIED_COMMAND = 'applied_command'
INPUTS = 3

#: Why an input is held or sampled (``InputHold.reasons``).
REASON_COMMAND = 'command: held over its period, as a plant holds it'
REASON_EXPLAINED = 'applied_command explained by the command: held'
REASON_UNEXPLAINED = 'applied_command not explained by the command (a lag or a measured ' \
                     'actuator output): sampled'
REASON_ANNOUNCED_HELD = 'applied_command alone, held as the plant announced'
REASON_ANNOUNCED_SAMPLED = 'applied_command alone, sampled as the plant announced (a lag)'
REASON_APPLIED_ONLY = 'applied_command alone, no command to explain it and no announcement ' \
                      'of the plant: sampled'


@dataclass(frozen=True)
class InputHold:
    """Per input (u, γ1, γ2): held over its period (True) or sampled (False), and why.

    :ivar source: the topic replayed, :data:`COMMAND` or :data:`APPLIED_COMMAND`.
    """

    source: str
    held: tuple[bool, bool, bool]
    reasons: tuple[str, str, str]

    @property
    def all_held(self) -> bool:
        return all(self.held)

    @property
    def none_held(self) -> bool:
        return not any(self.held)


def held_inputs(applied: NDArray, command: NDArray) -> NDArray[np.bool_]:
    """Per input: True when every applied value a_k is what a plant holding commands applies:
    the command of that instant c_k, ±its saturation bound (|c_k| beyond it), a command of an
    earlier instant c_j, j < k (a real-time plant holding the newest command it had: a stale
    period, or a late answer applied a period after), the previous applied value, or 0 (the
    fallback without a controller); False otherwise (a lag's output moves every period).

    :param applied: (R, 3) applied inputs, NaN where none.
    :param command: (R, 3) commands on the same rows, NaN where none.
    """
    out = np.ones(INPUTS, dtype=bool)
    for i in range(INPUTS):
        a, c = applied[:, i], command[:, i]
        known = np.isfinite(a)
        if not known.any():
            continue
        bound = np.max(np.abs(a[known]))
        previous = np.concatenate([[np.nan], a[:-1]])
        explained = ((a == c) | ((np.abs(a) == bound) & (np.abs(c) >= bound))
                     | (a == previous) | (a == 0.0))
        if not np.all(explained[known]):
            # an earlier command: the first row each command value was seen at
            first: dict[float, int] = {}
            for j, value in enumerate(c.tolist()):
                if value == value and value not in first:
                    first[value] = j
            for k in np.flatnonzero(known & ~explained):
                j = first.get(float(a[k]))
                if j is not None and j < k:
                    explained[k] = True
        out[i] = bool(np.all(explained[known]))
    return out


def input_hold(source: str, applied: NDArray | None = None, command: NDArray | None = None,
               announced: Sequence[bool] | None = None) -> InputHold:
    """The rule of the module docstring.

    :param source: the topic replayed (:data:`COMMAND` or :data:`APPLIED_COMMAND`).
    :param applied: (R, 3) the applied inputs (needed for ``applied_command``).
    :param command: (R, 3) the commands on the same rows, when the recording has them.
    :param announced: per input, held (True) or lagged (False), as the plant announced it.
    """
    if source == COMMAND:
        return InputHold(COMMAND, (True,) * INPUTS, (REASON_COMMAND,) * INPUTS)
    if source != APPLIED_COMMAND:
        raise ValueError(f'source = {source!r}: {COMMAND!r} or {APPLIED_COMMAND!r}')
    if command is not None:
        if applied is None:
            raise ValueError('applied_command replayed: the applied inputs are needed')
        held = tuple(bool(h) for h in held_inputs(applied, command))
        return InputHold(APPLIED_COMMAND, held,
                         tuple(REASON_EXPLAINED if h else REASON_UNEXPLAINED for h in held))
    if announced is not None:
        held = tuple(bool(h) for h in announced)
        if len(held) != INPUTS:
            raise ValueError(f'announced hold {announced!r}: one flag per input ({INPUTS})')
        return InputHold(APPLIED_COMMAND, held, tuple(
            REASON_ANNOUNCED_HELD if h else REASON_ANNOUNCED_SAMPLED for h in held))
    return InputHold(APPLIED_COMMAND, (False,) * INPUTS, (REASON_APPLIED_ONLY,) * INPUTS)
