"""SLSQP compiled with numba: SciPy 1.17's C code (``__slsqp.c``, ``__nnls.c``) ported line
by line, for the search of the free constants of the stability conditions
(:mod:`.stability_compiled`), which runs SLSQP eight times per gain/plant set: from Python the
search cost ~0.4 s a set (SciPy's ``minimize`` loop and a Python function per constraint
evaluation), compiled it costs milliseconds.

What is ported: the SQP iteration with its BFGS update of the LDL' factors and its L1 line
search (``__slsqp_body``), the least-squares subproblem (``lsq``), ``lsei`` without equality
constraints, ``lsi``, ``ldp`` and the NNLS of Lawson and Hanson.  :func:`slsqp_step` is the
reverse-communication entry of ``scipy.optimize._slsqplib.slsqp``: the same state (the ``SD_*``
doubles and ``SI_*`` integers of the C struct), the same arrays and the same clamp of the
iterate to its bounds, so a caller loops as ``_minimize_slsqp`` does.

What is not: equality constraints (``meq > 0`` ends with mode 2) and the unconstrained
least-squares branch of ``lsei`` (``dgelsy``); a subproblem with bounds on every variable
always has inequality rows.

The BLAS and LAPACK routines the C code calls (ddot, dnrm2, dgemv, dtpmv, dtpsv, dtrsv, dtrsm,
daxpy, dscal, dgeqr2, dorm2r, dlarfg, dlarfgp, dlarf, dlartgp) are written out below as the
reference (netlib) algorithms on these small dense arrays (column-major, views into one
buffer as in the C code): called through OpenBLAS they cost ~40 µs a step, mostly the call
overhead of ~800 tiny calls in NNLS.  So the results are those of SciPy's SLSQP up to rounding,
not to the bit: OpenBLAS's kernels sum in another order (and use FMA).
``tests/test_stability.py`` drives this port and SciPy's C code with the same loop on random
problems (the augmented branch of inconsistent linearisations included) and compares exit
modes and end points.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

#: Doubles of the SLSQP state (C ``struct SLSQP_vars``), in a float64 vector.
SD_ACC, SD_ALPHA, SD_F0, SD_GS, SD_H1, SD_H2, SD_H3, SD_H4, SD_T, SD_T0, SD_TOL = range(11)
SD_SIZE = 11
#: Integers of the SLSQP state, in an int64 vector.
(SI_EXACT, SI_INCONSISTENT, SI_RESET, SI_ITER, SI_ITERMAX, SI_LINE, SI_M, SI_MEQ, SI_MODE,
 SI_N) = range(10)
SI_SIZE = 10
#: Exit modes of ``_minimize_slsqp`` (0 converged; 1 and -1 ask for evaluations).
EXIT_MODES = {0: 'Optimization terminated successfully',
              2: 'More equality constraints than independent variables',
              3: 'More than 3*n iterations in LSQ subproblem',
              4: 'Inequality constraints incompatible',
              5: 'Singular matrix E in LSQ subproblem',
              6: 'Singular matrix C in LSQ subproblem',
              7: 'Rank-deficient equality constraint subproblem HFTI',
              8: 'Positive directional derivative for linesearch',
              9: 'Iteration limit reached'}
_EPSMACH = 2.220446049250313e-16
_SAFMIN = 2.2250738585072014e-308           # dlamch('S')
_SMLNUM = _SAFMIN / (_EPSMACH / 2)          # dlarfgp's threshold on tau


def buffer_size(n: int, m: int, meq: int = 0) -> int:
    """The float64 work buffer ``_minimize_slsqp`` allocates for n variables and m
    constraints (its formula)."""
    size = (n * (n + 1) // 2 + 3 * m * n - (m + 5 * n + 7) * meq + 9 * m + 8 * n * n + 35 * n
            + meq * meq + 28)
    if m - meq == 0:
        size += 2 * n * (n + 1)
    return max(size, 1)


def new_state(n: int, m: int, acc: float, maxiter: int
              ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The state ``_minimize_slsqp`` starts from (mode 0)."""
    sd = np.zeros(SD_SIZE)
    sd[SD_ACC] = acc
    sd[SD_TOL] = 10.0 * acc
    si = np.zeros(SI_SIZE, dtype=np.int64)
    si[SI_ITERMAX] = maxiter
    si[SI_M] = m
    si[SI_N] = n
    return sd, si


# --- the BLAS and LAPACK routines, as the reference algorithms ---------------------------------
# Arrays are 1-D views; a matrix is column-major with its leading dimension (element (i, j) at
# i + j*ld).

@njit(cache=True)
def _ddot(n, x, y):  # pragma: no cover - compiled
    total = 0.0
    for i in range(n):
        total += x[i] * y[i]
    return total


@njit(cache=True)
def _dnrm2(n, x):  # pragma: no cover - compiled
    """‖x‖₂ with the scaling of the reference dnrm2 (no overflow for large entries)."""
    scale = 0.0
    for i in range(n):
        if abs(x[i]) > scale:
            scale = abs(x[i])
    if scale == 0.0:
        return 0.0
    total = 0.0
    for i in range(n):
        ratio = x[i] / scale
        total += ratio * ratio
    return scale * math.sqrt(total)


@njit(cache=True)
def _dscal(n, alpha, x):  # pragma: no cover - compiled
    for i in range(n):
        x[i] = alpha * x[i]


@njit(cache=True)
def _daxpy(n, alpha, x, y):  # pragma: no cover - compiled
    for i in range(n):
        y[i] = y[i] + alpha * x[i]


@njit(cache=True)
def _dgemv(transpose, m, n, alpha, a, lda, x, beta, y):  # pragma: no cover - compiled
    """y = beta y + alpha A x (``transpose`` False) or + alpha Aᵀ x (True), A (m, n)."""
    if m == 0 or n == 0:
        return
    if beta != 1.0:
        for i in range(n if transpose else m):
            y[i] = 0.0 if beta == 0.0 else beta * y[i]
    for j in range(n):
        if transpose:
            temp = 0.0
            for i in range(m):
                temp += a[i + j * lda] * x[i]
            y[j] = y[j] + alpha * temp
        else:
            temp = alpha * x[j]
            for i in range(m):
                y[i] = y[i] + temp * a[i + j * lda]


@njit(cache=True)
def _dtpmv_ltu(n, ap, x):  # pragma: no cover - compiled
    """x = Lᵀ x, L unit lower triangular packed by columns."""
    kk = 0
    for j in range(n):
        temp = x[j]
        k = kk + 1
        for i in range(j + 1, n):
            temp += ap[k] * x[i]
            k += 1
        x[j] = temp
        kk += n - j


@njit(cache=True)
def _dtpmv_lnu(n, ap, x):  # pragma: no cover - compiled
    """x = L x, L unit lower triangular packed by columns."""
    kk = n * (n + 1) // 2 - 1
    for j in range(n - 1, -1, -1):
        if x[j] != 0.0:
            temp = x[j]
            k = kk
            for i in range(n - 1, j, -1):
                x[i] = x[i] + temp * ap[k]
                k -= 1
        kk -= n - j


@njit(cache=True)
def _dtpsv_lnu(n, ap, x):  # pragma: no cover - compiled
    """Solve L x = b in place, L unit lower triangular packed by columns."""
    kk = 0
    for j in range(n):
        if x[j] != 0.0:
            temp = x[j]
            k = kk + 1
            for i in range(j + 1, n):
                x[i] = x[i] - temp * ap[k]
                k += 1
        kk += n - j


@njit(cache=True)
def _dtrsv_unn(n, a, lda, x):  # pragma: no cover - compiled
    """Solve U x = b in place, U upper triangular (lda)."""
    for j in range(n - 1, -1, -1):
        if x[j] != 0.0:
            x[j] = x[j] / a[j + j * lda]
            temp = x[j]
            for i in range(j - 1, -1, -1):
                x[i] = x[i] - temp * a[i + j * lda]


@njit(cache=True)
def _dtrsm_run(m, n, alpha, a, lda, b, ldb):  # pragma: no cover - compiled
    """B = alpha B U⁻¹ (side R, upper, no transpose, non-unit), B (m, n)."""
    for j in range(n):
        if alpha != 1.0:
            for i in range(m):
                b[i + j * ldb] = alpha * b[i + j * ldb]
        for k in range(j):
            if a[k + j * lda] != 0.0:
                for i in range(m):
                    b[i + j * ldb] = b[i + j * ldb] - a[k + j * lda] * b[i + k * ldb]
        temp = 1.0 / a[j + j * lda]
        for i in range(m):
            b[i + j * ldb] = temp * b[i + j * ldb]


@njit(cache=True)
def _dlapy2(x, y):  # pragma: no cover - compiled
    """sqrt(x² + y²) without overflow."""
    xa = abs(x)
    ya = abs(y)
    w = xa if xa > ya else ya
    z = ya if xa > ya else xa
    if z == 0.0:
        return w
    ratio = z / w
    return w * math.sqrt(1.0 + ratio * ratio)


@njit(cache=True)
def _dlarfg(n, alpha, x):  # pragma: no cover - compiled
    """Householder reflector H with H (alpha, x) = (beta, 0): returns (beta, tau); x becomes
    the vector v (v[0] = 1 implied)."""
    if n <= 1:
        return alpha, 0.0
    xnorm = _dnrm2(n - 1, x)
    if xnorm == 0.0:
        return alpha, 0.0
    beta = -math.copysign(_dlapy2(alpha, xnorm), alpha)
    tau = (beta - alpha) / beta
    _dscal(n - 1, 1.0 / (alpha - beta), x)
    return beta, tau


@njit(cache=True)
def _dlarfgp(n, alpha, x):  # pragma: no cover - compiled
    """As :func:`_dlarfg` with beta >= 0 (LAPACK dlarfgp)."""
    if n <= 0:
        return alpha, 0.0
    xnorm = _dnrm2(n - 1, x)
    if xnorm == 0.0:
        if alpha >= 0.0:
            return alpha, 0.0
        for i in range(n - 1):
            x[i] = 0.0
        return -alpha, 2.0
    beta = math.copysign(_dlapy2(alpha, xnorm), alpha)
    savealpha = alpha
    alpha = alpha + beta
    if beta < 0.0:
        beta = -beta
        tau = -alpha / beta
    else:
        alpha = xnorm * (xnorm / alpha)
        tau = alpha / beta
        alpha = -alpha
    if abs(tau) <= _SMLNUM:
        if savealpha >= 0.0:
            return beta, 0.0
        for i in range(n - 1):
            x[i] = 0.0
        return -savealpha, 2.0
    _dscal(n - 1, 1.0 / alpha, x)
    return beta, tau


@njit(cache=True)
def _dlarf_left(m, n, v, tau, c, ldc):  # pragma: no cover - compiled
    """C = (I − tau v vᵀ) C, C (m, n), v (m,)."""
    if tau == 0.0:
        return
    for j in range(n):
        total = 0.0
        for i in range(m):
            total += c[i + j * ldc] * v[i]
        temp = -tau * total
        for i in range(m):
            c[i + j * ldc] = c[i + j * ldc] + v[i] * temp


@njit(cache=True)
def _dlartgp(f, g):  # pragma: no cover - compiled
    """Plane rotation (cs, sn, r) with [cs sn; −sn cs] (f, g) = (r, 0) and r >= 0."""
    if g == 0.0:
        return math.copysign(1.0, f), 0.0, abs(f)
    if f == 0.0:
        return 0.0, math.copysign(1.0, g), abs(g)
    r = _dlapy2(f, g)
    return f / r, g / r, r


@njit(cache=True)
def _dgeqr2(m, n, a, lda, tau):  # pragma: no cover - compiled
    """QR factorisation A = Q R in place (Householder vectors below the diagonal)."""
    k = m if m < n else n
    for i in range(k):
        below = i + 1 if i + 1 < m else m - 1
        beta, tau[i] = _dlarfg(m - i, a[i + i * lda], a[below + i * lda:])
        a[i + i * lda] = beta
        if i < n - 1:
            aii = a[i + i * lda]
            a[i + i * lda] = 1.0
            _dlarf_left(m - i, n - i - 1, a[i + i * lda:], tau[i], a[i + (i + 1) * lda:], lda)
            a[i + i * lda] = aii


@njit(cache=True)
def _dorm2r_lt(m, n, k, a, lda, tau, c, ldc):  # pragma: no cover - compiled
    """C = Qᵀ C with Q from :func:`_dgeqr2`."""
    for i in range(k):
        aii = a[i + i * lda]
        a[i + i * lda] = 1.0
        _dlarf_left(m - i, n, a[i + i * lda:], tau[i], c[i:], ldc)
        a[i + i * lda] = aii


@njit(cache=True, inline='always')
def _fmax(a, b):  # pragma: no cover - compiled
    """C ``fmax``: the other argument if one is NaN."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a > b else b


# --- NNLS (__nnls.c) ------------------------------------------------------------------------

@njit(cache=True)
def _solve_permuted(a, m, zz, indices, indz, jj):  # pragma: no cover - compiled
    """Solve the triangular system of the columns of set P (``indices[:indz]``) for ``zz``
    in place, back to front; returns the C code's ``jj`` as it leaves the loop."""
    for k in range(indz):
        ip = indz - 1 - k
        if k != 0:
            for i in range(ip + 1):
                zz[i] = zz[i] - a[i + jj * m] * zz[ip + 1]
        jj = indices[ip]
        zz[ip] = zz[ip] / a[ip + jj * m]
    return jj


@njit(cache=True)
def _nnls(m, n, a, b, x, w, zz, indices, maxiter):  # pragma: no cover - compiled
    """``__nnls``: min |a x - b| subject to x >= 0, a (m, n) column-major (overwritten).
    Returns (rnorm, info)."""
    if m <= 0 or n <= 0:
        return 0.0, 2
    info = 1
    iz = 0
    izmax = 0
    jj = 0
    iteration = 0
    indz = 0
    tau = 0.0
    pivot = 1.0
    for i in range(n):
        indices[i] = i
    for i in range(n):
        x[i] = 0.0
    done = False
    while indz < (m if m < n else n):
        for i in range(indz, n):
            j = indices[i]
            w[j] = _ddot(m - indz, a[indz + j * m:], b[indz:])
        while True:
            wmax = 0.0
            for k in range(indz, n):
                j = indices[k]
                if w[j] > wmax:
                    wmax = w[j]
                    izmax = k
            if wmax <= 0.0:
                done = True
                break
            iz = izmax
            j = indices[iz]
            pivot, tau = _dlarfgp(m - indz, a[indz + j * m], a[indz + 1 + j * m:])
            unorm = _dnrm2(indz, a[j * m:]) if indz > 0 else 0.0
            spacing = np.nextafter(unorm, 2 * unorm) - unorm if unorm > 0.0 else 0.0
            if abs(pivot) > 100.0 * spacing:
                for i in range(m):
                    zz[i] = b[i]
                tmpint = m - indz
                pivot2 = a[indz + j * m]
                a[indz + j * m] = 1.0
                _dlarf_left(tmpint, 1, a[indz + j * m:], tau, zz[indz:], tmpint)
                ztest = zz[indz] / pivot
                if ztest > 0.0:
                    break
                a[indz + j * m] = pivot2
            w[j] = 0.0
        if done:
            break
        for i in range(m):
            b[i] = zz[i]
        indices[iz] = indices[indz]
        indices[indz] = j
        indz += 1
        if indz < n:
            tmpint = m - indz + 1
            for k in range(indz, n):
                jj = indices[k]
                _dlarf_left(tmpint, 1, a[indz - 1 + j * m:], tau, a[indz - 1 + jj * m:],
                            tmpint)
        a[indz - 1 + j * m] = pivot
        if indz < m:
            for i in range(indz, m):
                a[j * m + i] = 0.0
        w[j] = 0.0
        jj = _solve_permuted(a, m, zz, indices, indz, jj)
        while True:
            iteration += 1
            if iteration >= maxiter:
                info = 3
                done = True
                break
            alpha = 2.0
            for ip in range(indz):
                k = indices[ip]
                if zz[ip] <= 0.0:
                    t = -x[k] / (zz[ip] - x[k])
                    if alpha > t:
                        alpha = t
                        jj = ip
            if alpha == 2.0:
                break
            for ip in range(indz):
                k = indices[ip]
                x[k] = x[k] + alpha * (zz[ip] - x[k])
            i = indices[jj]
            while True:
                x[i] = 0.0
                if jj != indz - 1:
                    jj += 1
                    for j in range(jj, indz):
                        ii = indices[j]
                        indices[j - 1] = ii
                        cc, ss, r = _dlartgp(a[j - 1 + ii * m], a[j + ii * m])
                        a[j - 1 + ii * m] = r
                        a[j + ii * m] = 0.0
                        for k in range(n):
                            if k != ii:
                                tmp = a[j - 1 + k * m]
                                a[j - 1 + k * m] = cc * tmp + ss * a[j + k * m]
                                a[j + k * m] = -ss * tmp + cc * a[j + k * m]
                        tmp = b[j - 1]
                        b[j - 1] = cc * tmp + ss * b[j]
                        b[j] = -ss * tmp + cc * b[j]
                indz -= 1
                indices[indz] = i
                nobreak = False
                jj = 0
                while jj < indz:        # C's for loop: jj keeps the index it stopped at
                    i = indices[jj]
                    if x[i] <= 0.0:
                        break
                    if jj == indz - 1:
                        nobreak = True
                    jj += 1
                if nobreak:
                    break
            for i in range(m):
                zz[i] = b[i]
            jj = _solve_permuted(a, m, zz, indices, indz, jj)
        if done:
            break
        for k in range(indz):
            i = indices[k]
            x[i] = zz[k]
    if indz < m:
        rnorm = _dnrm2(m - indz, b[indz:])
    else:
        for i in range(n):
            w[i] = 0.0
        rnorm = 0.0
    return rnorm, info


# --- LDP, LSI, LSEI (meq = 0), LSQ ---------------------------------------------------------

@njit(cache=True)
def _ldp(m, n, g, h, x, buffer, indices, xnorm):  # pragma: no cover - compiled
    """min |x|²/2 subject to g x >= h (g (m, n) column-major); the multipliers go to
    ``buffer[:m]``.  Returns (xnorm, mode)."""
    if n <= 0:
        return xnorm, 2
    for i in range(n):
        x[i] = 0.0
    if m == 0:
        return xnorm, 1
    n1 = n + 1
    b = m * n1
    zz = (m + 1) * n1
    y = (m + 2) * n1
    w = (m + 2) * n1 + m
    for j in range(m):
        for i in range(n):
            buffer[i + j * n1] = g[j + i * m]
        buffer[n + j * n1] = h[j]
    for i in range(n):
        buffer[b + i] = 0.0
    buffer[b + n] = 1.0
    rnorm, mode = _nnls(n1, m, buffer[0:], buffer[b:], buffer[y:], buffer[w:],
                        buffer[zz:], indices, 3 * m)
    if mode != 1:
        return xnorm, mode
    if rnorm <= 0.0:
        return xnorm, 4
    fac = 1.0 - _ddot(m, h, buffer[y:])
    if not ((1.0 + fac) - 1.0 > 0.0):
        return xnorm, 4
    fac = 1.0 / fac
    _dgemv(True, m, n, fac, g, m, buffer[y:], 0.0, x)
    xnorm = _dnrm2(n, x)
    for i in range(m):
        buffer[i] = fac * buffer[y + i]
    return xnorm, 1


@njit(cache=True)
def _lsi(ma, mg, n, a, b, g, h, x, buffer, jw):  # pragma: no cover - compiled
    """min |a x - b| subject to g x >= h.  Returns (xnorm, mode)."""
    k = ma if ma < n else n
    _dgeqr2(ma, n, a, ma, buffer)
    _dorm2r_lt(ma, 1, k, a, ma, buffer, b, ma)
    xnorm = 0.0
    for i in range(k):
        if not (abs(a[i + i * ma]) >= _EPSMACH):
            return xnorm, 5
    _dtrsm_run(mg, n, 1.0, a, ma, g, mg)
    _dgemv(False, mg, n, -1.0, g, mg, b, 1.0, h)
    xnorm, mode = _ldp(mg, n, g, h, x, buffer, jw, xnorm)
    if mode != 1:
        return xnorm, mode
    _daxpy(n, 1.0, b, x)
    _dtrsv_unn(n, a, ma, x)
    tail = _dnrm2(ma - n, b[(n + 1 if n + 1 < ma else ma) - 1:])
    return math.hypot(xnorm, tail), mode


@njit(cache=True)
def _lsei(ma, mg, n, a, b, g, h, x, buffer, jw):  # pragma: no cover - compiled
    """``lsei`` without equality constraints (me = 0): its RQ steps are empty, what is left
    copies A, b, G and calls :func:`_lsi`.  Returns (xnorm, mode)."""
    for i in range(n):
        x[i] = 0.0
    gmults = 0
    wb = mg
    a2 = mg + ma
    g2 = mg + ma + ma * n
    scratch = mg + ma + (ma + mg) * n
    for i in range(mg):
        buffer[gmults + i] = 0.0
    for i in range(ma):
        buffer[wb + i] = b[i]
    for j in range(n):
        for i in range(ma):
            buffer[a2 + i + j * ma] = a[i + j * ma]
        for i in range(mg):
            buffer[g2 + i + j * mg] = g[i + j * mg]
    if mg == 0:                 # the unconstrained least squares (dgelsy): not ported
        return 0.0, 2
    xnorm, mode = _lsi(ma, mg, n, buffer[a2:], buffer[wb:], buffer[g2:], h, x,
                       buffer[scratch:], jw)
    for i in range(mg):
        buffer[gmults + i] = buffer[scratch + i]
    return xnorm, mode


@njit(cache=True)
def _lsq(m, meq, n, augment, aug_weight, lf, gradx, c, d, xl, xu, x, y, buffer, jw
         ):  # pragma: no cover - compiled
    """The QP subproblem of SLSQP as a least-squares problem (see the C comment).  ``lf``,
    ``xl``, ``xu``, ``x`` are views into SLSQP's buffer.  Returns mode."""
    orign = n
    mineq = m - meq
    ld = n
    if augment:
        ld = n + 1
        x[n] = 1.0
        xl[n] = 0.0
        xu[n] = 1.0
    for i in range((ld + 2) * ld):
        buffer[i] = 0.0
    wb = ld * (ld + 1)
    cursor = 0
    for j in range(n):
        diag = math.sqrt(lf[cursor])
        cursor += 1
        buffer[j + j * ld] = diag
        for i in range(j + 1, n):
            buffer[j + i * ld] = lf[cursor] * diag
            cursor += 1
    for i in range(n):
        buffer[wb + i] = gradx[i]
    _dtpsv_lnu(n, lf, buffer[wb:])
    cursor = 0
    for i in range(n):
        buffer[wb + i] /= -math.sqrt(lf[cursor])
        cursor += n - i
    if augment:
        buffer[ld * ld - 1] = aug_weight
        n += 1
    wg = n * (n + 1) + n + n * meq + meq
    wh = wg + (mineq + 2 * n) * ld
    for i in range((mineq + 2 * n) * (ld + 1)):
        buffer[wg + i] = 0.0
    nancount = 0
    nrow = mineq
    if m > meq:
        for i in range(mineq):
            buffer[wh + i] = -d[meq + i]
    for i in range(n):
        if math.isnan(xl[i]):
            nancount += 1
        else:
            buffer[wh + nrow] = xl[i]
            nrow += 1
    for i in range(n):
        if math.isnan(xu[i]):
            nancount += 1
        else:
            buffer[wh + nrow] = -xu[i]
            nrow += 1
    rows = mineq + 2 * n - nancount
    if m > meq:
        for j in range(orign):
            for i in range(mineq):
                buffer[wg + i + j * rows] = c[meq + i + j * m]
    if augment:
        for i in range(mineq):
            buffer[wg + i + orign * rows] = _fmax(-d[meq + i], 0.0)
    nrow = mineq
    for i in range(n):
        if not math.isnan(xl[i]):
            buffer[wg + nrow + i * rows] = 1.0
            nrow += 1
    for i in range(n):
        if not math.isnan(xu[i]):
            buffer[wg + nrow + i * rows] = -1.0
            nrow += 1
    scratch = wh + mineq + 2 * n
    _, mode = _lsei(ld, rows, n, buffer[0:], buffer[wb:], buffer[wg:], buffer[wh:], x,
                    buffer[scratch:], jw)
    if mode == 1:
        for i in range(mineq):
            y[meq + i] = buffer[scratch + i]
        for i in range(2 * n):
            y[m + i] = np.nan
    for i in range(n):
        if not math.isnan(xl[i]) and x[i] < xl[i]:
            x[i] = xl[i]
        elif not math.isnan(xu[i]) and x[i] > xu[i]:
            x[i] = xu[i]
    return mode


@njit(cache=True)
def _ldl_update(n, a, z, sigma, w):  # pragma: no cover - compiled
    """LDL' update of ``a`` (packed lower triangle) by sigma z z' (composite-t method)."""
    ij = 0
    if sigma == 0.0:
        return
    t = 1.0 / sigma
    if sigma <= 0.0:
        for i in range(n):
            w[i] = z[i]
        for i in range(n):
            v = w[i]
            t = t + v * v / a[ij]
            for j in range(i + 1, n):
                ij += 1
                w[j] = w[j] - v * a[ij]
            ij += 1
        if t >= 0.0:
            t = _EPSMACH / sigma
        for i in range(n):
            j = n - i - 1
            ij -= i + 1
            u = w[j]
            w[j] = t
            t = t - u * u / a[ij]
    for i in range(n):
        v = z[i]
        delta = v / a[ij]
        tp = w[i] if sigma < 0.0 else t + delta * v
        alpha = tp / t
        a[ij] = alpha * a[ij]
        if i == n - 1:
            return
        beta = delta / tp
        if alpha <= 4.0:
            for j in range(i + 1, n):
                ij += 1
                z[j] = z[j] - v * a[ij]
                a[ij] = a[ij] + beta * z[j]
        else:
            gamma = t / tp
            for j in range(i + 1, n):
                ij += 1
                u = a[ij]
                a[ij] = gamma * u + beta * z[j]
                z[j] = z[j] - v * u
        ij += 1
        t = tp


# --- the SLSQP iteration (__slsqp_body) ------------------------------------------------------

@njit(cache=True)
def _converged(sd, funx, d, m, meq, n, s, tolerance, badlin):  # pragma: no cover - compiled
    """The C code's convergence test after a line search (``acc``) or after repeated BFGS
    resets (``tol``): a small change of f or a short step, and a small constraint violation
    (left in ``h3``)."""
    sd[SD_H3] = 0.0
    for j in range(m):
        sd[SD_H1] = d[j] if j < meq else 0.0
        sd[SD_H3] = sd[SD_H3] + _fmax(-d[j], sd[SD_H1])
    return bool(((abs(funx - sd[SD_F0]) < tolerance) or (_dnrm2(n, s) < tolerance))
                and sd[SD_H3] < tolerance and not badlin and funx == funx)


_MODE0, _RESET, _ITER, _LINE, _MODE1, _L255, _MODEM1 = range(7)


@njit(cache=True)
def _slsqp_body(sd, si, funx, gradx, c, d, sol, mult, xl, xu, buffer, indices
                ):  # pragma: no cover - compiled
    n = si[SI_N]
    m = si[SI_M]
    meq = si[SI_MEQ]
    lda = m if m > 0 else 1
    n1 = n + 1
    n2 = n1 * n // 2
    x0 = n2
    mu = n2 + n
    s = n2 + n + m
    u = s + n1
    v = u + n1
    lsq_buffer = v + n1
    badlin = 0                  # a local of the C function: 0 at every entry
    mode = si[SI_MODE]
    label = _MODEM1 if mode == -1 else (_MODE1 if mode == 1 else _MODE0)
    while True:
        if label == _MODE0:
            si[SI_EXACT] = 0
            sd[SD_ACC] = abs(sd[SD_ACC])
            sd[SD_TOL] = 10 * sd[SD_ACC]
            si[SI_ITER] = 0
            si[SI_RESET] = 0
            for i in range(n):
                buffer[s + i] = 0.0
            for i in range(m):
                buffer[mu + i] = 0.0
            label = _RESET
        elif label == _RESET:
            si[SI_RESET] += 1
            if si[SI_RESET] > 5:
                label = _L255
                continue
            for i in range(n2):
                buffer[i] = 0.0
            j = 0
            for i in range(n):
                buffer[j] = 1.0
                j += n - i
            label = _ITER
        elif label == _ITER:
            si[SI_MODE] = 9
            if si[SI_ITER] >= si[SI_ITERMAX]:
                return
            si[SI_ITER] += 1
            for i in range(n):
                buffer[u + i] = -sol[i] + xl[i]
                buffer[v + i] = -sol[i] + xu[i]
            sd[SD_H4] = 1.0
            si[SI_MODE] = _lsq(m, meq, n, 0, 0.0, buffer[0:], gradx, c, d, buffer[u:],
                               buffer[v:], buffer[s:], mult, buffer[lsq_buffer:], indices)
            badlin = 0
            if si[SI_MODE] == 6 and n == meq:
                si[SI_MODE] = 4
            if si[SI_MODE] == 4:
                badlin = 1
                for i in range(n):
                    buffer[s + i] = 0.0
                sd[SD_H3] = 0.0
                rho = 100.0
                si[SI_INCONSISTENT] = 0
                while True:
                    si[SI_MODE] = _lsq(m, meq, n, 1, rho, buffer[0:], gradx, c, d,
                                       buffer[u:], buffer[v:], buffer[s:], mult,
                                       buffer[lsq_buffer:], indices)
                    sd[SD_H4] = 1.0 - buffer[s + n]
                    if si[SI_MODE] == 4:
                        rho *= 10.0
                        si[SI_INCONSISTENT] += 1
                        if si[SI_INCONSISTENT] > 5:
                            return
                        continue
                    elif si[SI_MODE] != 1:
                        return
                    break
            elif si[SI_MODE] != 1:
                return
            for i in range(n):
                buffer[v + i] = gradx[i]
            _dgemv(True, m, n, -1.0, c, lda, mult, 1.0, buffer[v:])
            sd[SD_F0] = funx
            for i in range(n):
                buffer[x0 + i] = sol[i]
            sd[SD_GS] = _ddot(n, gradx, buffer[s:])
            sd[SD_H1] = abs(sd[SD_GS])
            sd[SD_H2] = 0.0
            for j in range(m):
                sd[SD_H3] = d[j] if j < meq else 0.0
                sd[SD_H2] = sd[SD_H2] + _fmax(-d[j], sd[SD_H3])
                sd[SD_H3] = abs(mult[j])
                buffer[mu + j] = _fmax(sd[SD_H3], (buffer[mu + j] + sd[SD_H3]) / 2.0)
                sd[SD_H1] = sd[SD_H1] + sd[SD_H3] * abs(d[j])
            si[SI_MODE] = 0
            if (sd[SD_H1] < sd[SD_ACC] and sd[SD_H2] < sd[SD_ACC] and not badlin
                    and funx == funx):
                return
            sd[SD_H1] = 0.0
            for j in range(m):
                sd[SD_H3] = d[j] if j < meq else 0.0
                sd[SD_H1] += buffer[mu + j] * _fmax(-d[j], sd[SD_H3])
            sd[SD_T0] = funx + sd[SD_H1]
            sd[SD_H3] = sd[SD_GS] - sd[SD_H1] * sd[SD_H4]
            si[SI_MODE] = 8
            if sd[SD_H3] >= 0.0:
                label = _RESET
                continue
            si[SI_LINE] = 0
            sd[SD_ALPHA] = 1.0
            label = _LINE
        elif label == _LINE:
            si[SI_LINE] += 1
            sd[SD_H3] = sd[SD_ALPHA] * sd[SD_H3]
            _dscal(n, sd[SD_ALPHA], buffer[s:])
            for i in range(n):
                sol[i] = buffer[x0 + i]
            _daxpy(n, 1.0, buffer[s:], sol)
            si[SI_MODE] = 1
            return
        elif label == _MODE1:
            sd[SD_T] = funx
            for j in range(m):
                sd[SD_H1] = d[j] if j < meq else 0.0
                sd[SD_T] = sd[SD_T] + buffer[mu + j] * _fmax(-d[j], sd[SD_H1])
            sd[SD_H1] = sd[SD_T] - sd[SD_T0]
            if not ((sd[SD_H1] <= (sd[SD_H3] / 10.0)) or (si[SI_LINE] > 10)):
                sd[SD_ALPHA] = _fmax(sd[SD_H3] / (2.0 * (sd[SD_H3] - sd[SD_H1])), 0.1)
                label = _LINE
                continue
            converged = _converged(sd, funx, d, m, meq, n, buffer[s:], sd[SD_ACC], badlin)
            si[SI_MODE] = 0 if converged else -1
            return
        elif label == _L255:        # relaxed test after a positive directional derivative
            converged = _converged(sd, funx, d, m, meq, n, buffer[s:], sd[SD_TOL], badlin)
            si[SI_MODE] = 0 if converged else 8
            return
        else:                                   # _MODEM1: gradients at the new iterate
            for i in range(n):
                buffer[u + i] = gradx[i]
            _dgemv(True, m, n, -1.0, c, lda, mult, 1.0, buffer[u:])
            for i in range(n):
                buffer[u + i] = buffer[u + i] - buffer[v + i]
            for i in range(n):
                buffer[v + i] = buffer[s + i]
            _dtpmv_ltu(n, buffer, buffer[v:])
            j = 0
            for i in range(n):
                buffer[v + i] = buffer[j] * buffer[v + i]
                j += n - i
            _dtpmv_lnu(n, buffer, buffer[v:])
            sd[SD_H1] = _ddot(n, buffer[s:], buffer[u:])
            sd[SD_H2] = _ddot(n, buffer[s:], buffer[v:])
            sd[SD_H3] = 0.2 * sd[SD_H2]
            if sd[SD_H1] < sd[SD_H3]:
                sd[SD_H4] = (sd[SD_H2] - sd[SD_H3]) / (sd[SD_H2] - sd[SD_H1])
                sd[SD_H1] = sd[SD_H3]
                _dscal(n, sd[SD_H4], buffer[u:])
                _daxpy(n, 1.0 - sd[SD_H4], buffer[v:], buffer[u:])
            if sd[SD_H1] == 0.0 or sd[SD_H2] == 0.0:
                label = _RESET
                continue
            _ldl_update(n, buffer[0:], buffer[u:], 1.0 / sd[SD_H1], buffer[v:])
            _ldl_update(n, buffer[0:], buffer[v:], -1.0 / sd[SD_H2], buffer[u:])
            label = _ITER


@njit(cache=True)
def slsqp_step(sd, si, funx, gradx, c, d, sol, mult, xl, xu, buffer, indices
               ):  # pragma: no cover - compiled
    """One call of ``_slsqplib.slsqp``: advance SLSQP until it needs the function and
    constraints at ``sol`` (``si[SI_MODE] == 1``), their gradients (``-1``), or has ended
    (0: converged; 2-9 as in ``_minimize_slsqp.exit_modes``).

    :param sd, si: the state, ``SD_*`` doubles and ``SI_*`` integers (mode 0 on the first call).
    :param funx: f at ``sol``; ``gradx`` (n,) its gradient.
    :param c: (m, n) constraint normals, column-major flat (m n,); ``d`` (m,) the constraints.
    :param sol: (n,) the iterate (overwritten: the next point to evaluate).
    :param mult: (m + 2n + 2,) multipliers; ``xl``, ``xu`` (n,) finite bounds.
    :param buffer: (:func:`buffer_size`,) float64 work; ``indices`` (m + 2n + 2,) int64 work.
    """
    if si[SI_MEQ] != 0:
        si[SI_MODE] = 2
        return
    _slsqp_body(sd, si, funx, gradx, c, d, sol, mult, xl, xu, buffer, indices)
    if si[SI_MODE] == 1 or si[SI_MODE] == -1:
        # the binding's clamp: an iterate a few ulps outside its bounds is put on them
        for i in range(si[SI_N]):
            if not math.isnan(xl[i]) and sol[i] < xl[i]:
                sol[i] = xl[i]
            elif not math.isnan(xu[i]) and sol[i] > xu[i]:
                sol[i] = xu[i]


def minimize(fun, grad, constraints, jacobian, x0, bounds, *, ftol: float = 1e-6,
             maxiter: int = 100) -> tuple[NDArray[np.float64], int, int]:
    """``scipy.optimize.minimize(method='SLSQP')`` with inequality constraints
    ``constraints(x) >= 0`` and their Jacobian, driven from Python with :func:`slsqp_step`
    (the loop of ``_minimize_slsqp``; for tests and one-off use: the search of
    :mod:`.stability_compiled` runs the loop compiled).

    :param bounds: (lower, upper) arrays, finite.
    :return: (x, exit mode, iterations).
    """
    lower, upper = (np.asarray(b, dtype=np.float64) for b in bounds)
    x = np.clip(np.asarray(x0, dtype=np.float64), lower, upper)
    n = x.size
    d = np.atleast_1d(np.asarray(constraints(x), dtype=np.float64))
    m = d.size
    sd, si = new_state(n, m, ftol, maxiter)
    mult = np.zeros(m + 2 * n + 2)
    work = np.zeros(buffer_size(n, m))
    indices = np.zeros(m + 2 * n + 2, dtype=np.int64)
    fx = float(fun(x))
    g = np.asarray(grad(x), dtype=np.float64)
    c = np.asfortranarray(np.atleast_2d(jacobian(x)), dtype=np.float64).ravel(order='F')
    while True:
        slsqp_step(sd, si, fx, g, c, d, x, mult, lower, upper, work, indices)
        mode = int(si[SI_MODE])
        if mode == 1:
            fx = float(fun(x))
            d = np.atleast_1d(np.asarray(constraints(x), dtype=np.float64))
        if mode == -1:
            g = np.asarray(grad(x), dtype=np.float64)
            c = np.asfortranarray(np.atleast_2d(jacobian(x)), dtype=np.float64).ravel(order='F')
        if abs(mode) != 1:
            return x, mode, int(si[SI_ITER])
