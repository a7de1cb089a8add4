"""Boundary disturbances d1 (tip force), d2 (tip torque), d3 (hub torque) of eqs. (5)-(7).

A disturbance is any callable mapping an array of times (s) to an array of shape (len(t), 3)
in ``layout.DISTURBANCE_FIELDS`` order.  The plant samples it at the ends of each step.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


class Disturbance(Protocol):
    def __call__(self, t: NDArray[np.float64]) -> NDArray[np.float64]: ...


def paper_disturbance(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Eqs. (61)-(62): d1 = d2 = (sin 10πt + cos 3πt)/4, d3 = cos 3πt."""
    t = np.asarray(t, dtype=np.float64)
    out = np.empty((t.size, 3))
    cos3 = np.cos(3.0 * np.pi * t)
    out[:, 0] = 0.25 * (np.sin(10.0 * np.pi * t) + cos3)
    out[:, 1] = out[:, 0]
    out[:, 2] = cos3
    return out


def zero_disturbance(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """No disturbance."""
    return np.zeros((np.size(t), 3))


def from_function(fn: Callable[[float], tuple[float, float, float]]) -> Disturbance:
    """Wrap a scalar user function ``fn(t) -> (d1, d2, d3)`` as a :class:`Disturbance`."""
    def sampled(t: NDArray[np.float64]) -> NDArray[np.float64]:
        values = np.array([fn(float(tk)) for tk in np.atleast_1d(t)], dtype=np.float64)
        if values.shape != (np.size(t), 3) or not np.all(np.isfinite(values)):
            raise ValueError('disturbance function must return three finite numbers per time')
        return values
    return sampled


#: Names accepted where a disturbance is chosen by a string (scenario files, node parameter).
NAMED_DISTURBANCES: dict[str, Disturbance] = {
    'paper': paper_disturbance,
    'zero': zero_disturbance,
}


def scaled(disturbance: Disturbance, scale: float) -> Disturbance:
    """``disturbance`` with d1, d2, d3 multiplied by ``scale`` (the same callable for 1.0, so
    an unscaled run keeps its bits)."""
    if scale == 1.0:
        return disturbance

    def scaled_disturbance(t: NDArray[np.float64]) -> NDArray[np.float64]:
        return scale * disturbance(t)
    return scaled_disturbance


def resolve(disturbance: str | Disturbance) -> Disturbance:
    """A disturbance from its name in :data:`NAMED_DISTURBANCES` or a callable."""
    if isinstance(disturbance, str):
        try:
            return NAMED_DISTURBANCES[disturbance]
        except KeyError:
            raise ValueError(f'disturbance = {disturbance!r} is not known: must be one of '
                             f'{sorted(NAMED_DISTURBANCES)} or a function of time') from None
    if not callable(disturbance):
        raise ValueError(f'disturbance = {disturbance!r} must be a name or a callable')
    return disturbance
