"""Compiled observers of the plant: the boundary measurement and the energy (numba, cached).

:func:`measure_into` and :func:`energy_into` are :meth:`Plant.measurement` and
:meth:`Plant.energy` transcribed for numba with the same operation order, so that a compiled
loop (``timo_offline.batch_loop``) records the same bits as the Python loop that calls the
``Plant`` methods.  Three details make that hold:

- the beam sums ``np.dot(beam_m, v**2)`` etc. call BLAS ``ddot`` in both numpy and numba (numba
  reaches it through SciPy's BLAS, numpy through its own; the tests check that they agree bit
  for bit on this machine);
- the payload and hub terms are written ``0.5 * M * float(v[-1]) ** 2`` in ``Plant.energy``:
  CPython evaluates a float ``** 2`` with the C library's ``pow``, which differs from ``x * x``
  in the last bit for about one value in a thousand, so :func:`libm_pow` calls that same
  ``pow`` (under a private symbol name, so that LLVM does not rewrite ``pow(x, 2)`` as
  ``x * x``);
- sums of the parts are taken left to right from the first part, as Python's ``sum`` does.

Names: ``w`` ω_i, ``phi`` φ_i, ``v`` ẏ_i, ``phid`` φ̇_i (length N+1), ``hub`` = [θ, θ̇], ``z``
node positions, ``beam_m``/``beam_j`` the beam's own lumped masses ρ dz and inertias Iρ dz
(halved at the ends, payload excluded), as in :meth:`Plant.energy`.
"""
from __future__ import annotations

import ctypes
import ctypes.util

import llvmlite.binding as llvm
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

from timo_msgs_py.layout import (
    HUB_ANGLE,
    HUB_ANGLE_RATE,
    TIP_DEFLECTION,
    TIP_DEFLECTION_RATE,
    TIP_ROTATION,
    TIP_ROTATION_RATE,
    TIP_ROTATION_SLOPE,
    TIP_ROTATION_SLOPE_RATE,
    TIP_SLOPE,
    TIP_SLOPE_RATE,
)

#: Order of the energy parts written by :func:`energy_into` (``EnergyParts`` field order).
ENERGY_PARTS = ('beam_kinetic', 'beam_rotary', 'bending', 'shear', 'tip_kinetic',
                'tip_rotary', 'hub_kinetic')

# The C library's pow, the one CPython's float ** calls, under a name LLVM does not know.
_POW_SYMBOL = 'timo_observers_libm_pow'
_libm = ctypes.CDLL(ctypes.util.find_library('m'))
llvm.add_symbol(_POW_SYMBOL, ctypes.cast(_libm.pow, ctypes.c_void_p).value)


@intrinsic
def libm_pow(typingctx, x, y):  # pragma: no cover - compiled
    """``pow(x, y)`` of the C library (bit for bit CPython's ``float ** float``)."""
    sig = types.float64(types.float64, types.float64)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType(), ir.DoubleType()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, _POW_SYMBOL)
        return builder.call(fn, args)
    return sig, codegen


@njit(cache=True)
def measure_into(w: NDArray[np.float64], phi: NDArray[np.float64], v: NDArray[np.float64],
                 phid: NDArray[np.float64], hub: NDArray[np.float64], z: NDArray[np.float64],
                 dz: float, out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """The boundary measurement into ``out`` (10,), ``MEASUREMENT_FIELDS`` order.

    ω'(l), φ'(l) and their rates: one-sided (3 f_N − 4 f_{N−1} + f_{N−2}) / (2 dz);
    ω̇_i = ẏ_i − z_i θ̇.
    """
    n = w.shape[0] - 1
    theta_rate = hub[1]
    two_dz = 2.0 * dz
    wd_n = v[n] - z[n] * theta_rate
    wd_n1 = v[n - 1] - z[n - 1] * theta_rate
    wd_n2 = v[n - 2] - z[n - 2] * theta_rate
    out[HUB_ANGLE] = hub[0]
    out[HUB_ANGLE_RATE] = theta_rate
    out[TIP_DEFLECTION] = w[n]
    out[TIP_DEFLECTION_RATE] = wd_n
    out[TIP_SLOPE] = (3.0 * w[n] - 4.0 * w[n - 1] + w[n - 2]) / two_dz
    out[TIP_SLOPE_RATE] = (3.0 * wd_n - 4.0 * wd_n1 + wd_n2) / two_dz
    out[TIP_ROTATION] = phi[n]
    out[TIP_ROTATION_RATE] = phid[n]
    out[TIP_ROTATION_SLOPE] = (3.0 * phi[n] - 4.0 * phi[n - 1] + phi[n - 2]) / two_dz
    out[TIP_ROTATION_SLOPE_RATE] = (3.0 * phid[n] - 4.0 * phid[n - 1] + phid[n - 2]) / two_dz


@njit(cache=True)
def energy_into(w: NDArray[np.float64], phi: NDArray[np.float64], v: NDArray[np.float64],
                phid: NDArray[np.float64], hub: NDArray[np.float64], dz: float,
                beam_m: NDArray[np.float64], beam_j: NDArray[np.float64], bending: float,
                shear: float, tip_mass: float, tip_inertia: float, hub_inertia: float,
                scratch: NDArray[np.float64], parts: NDArray[np.float64]
                ) -> None:  # pragma: no cover - compiled
    """The energy parts of SPEC.md into ``parts`` (7,) in :data:`ENERGY_PARTS` order, J.

    E = ½ρ∫ẏ² + ½Iρ∫φ̇² + ½EI∫φ'² + ½K∫(φ − ω')² + ½M ẏ(l)² + ½J φ̇(l)² + ½Ih θ̇², with the
    shear strain γ_s = (ω_{s+1} − ω_s)/dz − (φ_s + φ_{s+1})/2 and the curvature
    κ_s = (φ_{s+1} − φ_s)/dz on the segments.  ``scratch``: (3, N+1) work array.
    """
    n = w.shape[0] - 1
    square = scratch[0]
    gamma = scratch[1, :n]
    kappa = scratch[2, :n]
    for i in range(n + 1):
        square[i] = v[i] * v[i]
    parts[0] = 0.5 * np.dot(beam_m, square)
    for i in range(n + 1):
        square[i] = phid[i] * phid[i]
    parts[1] = 0.5 * np.dot(beam_j, square)
    for s in range(n):
        gamma[s] = (w[s + 1] - w[s]) / dz - 0.5 * (phi[s] + phi[s + 1])
        kappa[s] = (phi[s + 1] - phi[s]) / dz
    parts[2] = 0.5 * bending * dz * np.dot(kappa, kappa)
    parts[3] = 0.5 * shear * dz * np.dot(gamma, gamma)
    parts[4] = 0.5 * tip_mass * libm_pow(v[n], 2.0)
    parts[5] = 0.5 * tip_inertia * libm_pow(phid[n], 2.0)
    parts[6] = 0.5 * hub_inertia * libm_pow(hub[1], 2.0)
