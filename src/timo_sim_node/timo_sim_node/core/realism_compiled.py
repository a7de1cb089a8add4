"""Compiled ports of the actuator and sensor models of :mod:`.realism` (numba, cached).

:func:`sense_into` is :meth:`.realism.Sensor.measure` and :func:`actuate_into` the saturation
and lag of :meth:`.realism.Actuators.advance`, transcribed for the compiled batch loop
(``timo_offline.batch_loop``) with the same operations in the same order (``math.floor`` is
the C library's ``floor`` in both; the noise is numpy's, drawn in Python by
:func:`.realism.noise_table` and passed in), so that the batch loop gives the Python loop's
bits with the options on.  The Python classes stay the reference.

Arrays: ``sigma``, ``bias``, ``quantisation`` (10,) per measured quantity; ``line`` (d + 1, 10)
the delay line; ``limits``, ``factors`` (e^{−Δt/τ}) (3,) per input, ``lagged`` (3,) bool,
``state`` (3,) the lag outputs; ``saturated`` (4,) int64 counts (per input, then any).
"""
from __future__ import annotations

import math

from numba import njit

#: |x / q| at and above which x is already a whole multiple of q (2^52; realism's constant).
_QUANTISATION_LIMIT = 4503599627370496.0


@njit(cache=True)
def sense_into(truth, sigma, bias, quantisation, noisy, noise, line, k, delay,
               out):  # pragma: no cover - compiled
    """The published measurement of control instant ``k`` into ``out`` (10,).

    :param noise: (10,) n of this instant (read when ``noisy``).
    :param line: (delay + 1, 10) delay line (written).
    """
    size = truth.shape[0]
    sample = line[k % (delay + 1)] if delay > 0 else out
    for i in range(size):
        x = truth[i] + bias[i]
        if noisy:
            x = x + sigma[i] * noise[i]
        q = quantisation[i]
        if q > 0.0:
            r = x / q
            if abs(r) < _QUANTISATION_LIMIT:
                x = q * math.floor(r + 0.5)
        sample[i] = x
    if delay == 0:
        return
    if k == 0:
        for j in range(1, delay + 1):
            line[j, :] = line[0]
    out[:] = line[(k + 1) % (delay + 1)]        # = k − delay modulo delay + 1


@njit(cache=True)
def limit_into(command, limits, out):  # pragma: no cover - compiled
    """``command`` saturated at ``limits`` (0: none) into ``out``; True if any was beyond."""
    beyond = False
    for i in range(3):
        c = command[i]
        b = limits[i]
        if b > 0.0:
            if c > b:
                c = b
            elif c < -b:
                c = -b
            if c != command[i]:
                beyond = True
        out[i] = c
    return beyond


@njit(cache=True)
def actuate_into(command, limits, factors, lagged, any_lag, state, saturated, steps, dist,
                 forcing, applied):  # pragma: no cover - compiled
    """One control period of the actuators: ``applied`` (3,) = the input at its start.

    Without lag the saturated command is in ``applied`` and the caller integrates it held;
    with lag ``forcing`` (steps + 1, 3) is the disturbance ``dist`` (steps + 1, 3) plus the
    inputs at the step ends (d1 + u, d2 + γ2, d3 + γ1), for the kernel with a zero command.
    :return: True when ``forcing`` is to be used (some input lags).
    """
    beyond = False
    for i in range(3):
        b = limits[i]
        if b > 0.0 and (command[i] > b or command[i] < -b):
            saturated[i] += 1
            beyond = True
    if beyond:
        saturated[3] += 1
    limit_into(command, limits, applied)
    if not any_lag:
        return False
    # rows of inputs (u, γ1, γ2) at the step ends, as Actuators.advance builds them
    for j in range(steps + 1):
        forcing[j, 0] = applied[0]
        forcing[j, 1] = applied[2]
        forcing[j, 2] = applied[1]
    # column of each input among the disturbance samples (d1, d2, d3)
    for i in range(3):
        if lagged[i]:
            column = 0 if i == 0 else (2 if i == 1 else 1)
            target = applied[i]
            factor = factors[i]
            a = state[i]
            forcing[0, column] = a
            for j in range(steps):
                a = target + (a - target) * factor
                forcing[j + 1, column] = a
            state[i] = a
            applied[i] = forcing[0, column]
    for j in range(steps + 1):
        for column in range(3):
            forcing[j, column] = dist[j, column] + forcing[j, column]
    return True
