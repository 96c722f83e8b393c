"""Compiled (numba) kernels of :mod:`sono_mj.confidence`: the linear system of one image.

Imported by :mod:`sono_mj.confidence` only for ``backend="multifrontal"`` (numba is
needed here and in :mod:`sono_mj.multifrontal`, nowhere else). :func:`system_values`
computes what :func:`sono_mj.confidence.system_values_numpy` computes, the weights,
degrees and right-hand side of the module docstring of :mod:`sono_mj.confidence`, in one
compiled pass written straight into the cached pattern; the confidence module's
self-check compares the two on every process's first use.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from sono_mj.confidence import EPS as _EPS
from sono_mj.confidence import WEIGHT_FLOOR as _WEIGHT_FLOOR
from sono_mj.simd import JIT_OPTIONS
from sono_mj.simd import LANES as _W
from sono_mj.simd import ld, st, vabs, vhmax, vhmin, vload, vmax, vmin, vsub, vzero

__all__ = ["system_values", "unknowns_into_map", "FAST_EXP", "exp_nonpositive"]

# Fused multiply-adds in the exponential's polynomial (half its instructions; also more accurate).
FAST_EXP = {"contract"}


@intrinsic
def _float_from_bits(typingctx, bits):
    """Reinterpret an int64 as the float64 with those bits (LLVM bitcast, vectorisable)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float64))

    return sig, codegen


_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # ln 2 split so that n * _LN2_HI is exact
_LN2_LO = 1.90821492927058770002e-10


@njit(**JIT_OPTIONS, inline="always")
def exp_nonpositive(x):
    """``exp(x)`` for ``x <= 0`` within about 1 ulp, in code the compiler can vectorise.

    ``x = n ln2 + r`` with ``|r| <= ln2 / 2``; ``exp(r)`` by its Taylor series to ``r^13``
    (truncation < 1e-17 relative); ``2^n`` built from its exponent bits. ``x`` below
    -700 is taken as -700 (``exp(-700)`` ~ 1e-304): the weights add 1e-5 to it anyway.
    libm's scalar ``exp`` made up half of the time of :func:`system_values`.
    """
    x = max(x, -700.0)
    n = np.floor(x * _LOG2E + 0.5)
    r = (x - n * _LN2_HI) - n * _LN2_LO
    p = 1.6059043836821613e-10  # 1/13!
    p = p * r + 2.08767569878681e-09
    p = p * r + 2.505210838544172e-08
    p = p * r + 2.755731922398589e-07
    p = p * r + 2.7557319223985893e-06
    p = p * r + 2.48015873015873e-05
    p = p * r + 0.0001984126984126984
    p = p * r + 0.001388888888888889
    p = p * r + 0.008333333333333333
    p = p * r + 0.041666666666666664
    p = p * r + 0.16666666666666666
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    return p * _float_from_bits((np.int64(n) + 1023) << 52)


@njit(**JIT_OPTIONS, nogil=True)
def _normalised_image(x, alpha, y):
    """Steps 1-2 of the module docstring into ``y``; returns the largest absolute
    difference across vertical edges and across all the others.

    The reductions run on explicit vectors (:mod:`sono_mj.simd`): numba's own ``min``,
    ``max`` and ``abs`` keep NaN semantics that stop LLVM from vectorising them (``x``
    is finite, checked before). Minima and maxima are exact, so the result is the
    same as that of plain loops.
    """
    h, w = x.shape
    xf = x.ravel()
    yf = y.ravel()
    n = h * w
    lo = ld(xf, 0)
    hi = lo
    i = 0
    if n >= _W:
        vlo = vload(xf, 0)
        vhi = vlo
        i = _W
        while i + _W <= n:
            v = vload(xf, i)
            vlo = vmin(vlo, v)
            vhi = vmax(vhi, v)
            i += _W
        lo = vhmin(vlo)
        hi = vhmax(vhi)
    while i < n:
        lo = min(lo, ld(xf, i))
        hi = max(hi, ld(xf, i))
        i += 1
    den0 = (hi - lo) + _EPS
    for r in range(h):
        att = 1.0 - np.exp(-alpha * (r / (h - 1)))
        o = r * w
        for c in range(w):
            st(yf, o + c, (ld(xf, o + c) - lo) / den0 * att)
    vmv = vzero()
    vmo = vzero()  # horizontal, diagonal and anti-diagonal share the +gamma
    mv = 0.0
    mo = 0.0
    for r in range(h):
        o = r * w
        c = 0
        while c + _W <= w - 1:
            vmo = vmax(vmo, vabs(vsub(vload(yf, o + c + 1), vload(yf, o + c))))
            c += _W
        while c < w - 1:
            mo = max(mo, abs(ld(yf, o + c + 1) - ld(yf, o + c)))
            c += 1
        if r > 0:
            u = o - w
            c = 0
            while c + _W <= w:
                vmv = vmax(vmv, vabs(vsub(vload(yf, o + c), vload(yf, u + c))))
                c += _W
            while c < w:
                mv = max(mv, abs(ld(yf, o + c) - ld(yf, u + c)))
                c += 1
            c = 0
            while c + _W <= w - 1:
                vmo = vmax(vmo, vabs(vsub(vload(yf, o + c + 1), vload(yf, u + c))))
                vmo = vmax(vmo, vabs(vsub(vload(yf, o + c), vload(yf, u + c + 1))))
                c += _W
            while c < w - 1:
                mo = max(mo, abs(ld(yf, o + c + 1) - ld(yf, u + c)), abs(ld(yf, o + c) - ld(yf, u + c + 1)))
                c += 1
    return max(mv, vhmax(vmv)), max(mo, vhmax(vmo))


@njit(**JIT_OPTIONS, nogil=True, fastmath=FAST_EXP)
def system_values(x, alpha, beta, gamma, pos, inv, data, b):
    """Fill the confidence system of the (raw, finite, h >= 3) image ``x``.

    Writes ``data``, the lower-triangular CSC values of ``P L_UU P^T`` (``pos[v]`` is the
    CSC position of value ``v`` of the layout ``[degrees (n) | vertical | horizontal |
    diagonal | anti-diagonal]`` between unknowns), and ``b``, the right-hand side in
    elimination order (``inv[u]`` is the position of unknown ``u``). Edge weights as in
    the module docstring: vertical ``(r, c)-(r+1, c)``, horizontal ``(r, c)-(r, c+1)``,
    diagonal ``(r, c)-(r+1, c+1)``, anti-diagonal ``(r, c+1)-(r+1, c)``.
    """
    h, w = x.shape
    nr = h - 2
    n = nr * w
    y = np.empty((h, w))
    mv, mo = _normalised_image(x, alpha, y)
    den1 = max(mv, mo) + _EPS
    m2 = mv / den1
    if w > 1:
        m2 = max(m2, mo / den1 + gamma)
    k = -beta / (m2 + _EPS)
    # Weights in contiguous arrays first, so that the exponentials vectorise.
    wv = np.empty((h - 1, w))
    wh = np.empty((h, w - 1))
    wd = np.empty((h - 1, w - 1))
    wa = np.empty((h - 1, w - 1))
    kd = k / den1
    kg = k * gamma
    for r in range(h - 1):
        for c in range(w):
            wv[r, c] = exp_nonpositive(kd * abs(y[r + 1, c] - y[r, c])) + _WEIGHT_FLOOR
    for r in range(h):
        for c in range(w - 1):
            wh[r, c] = exp_nonpositive(kd * abs(y[r, c + 1] - y[r, c]) + kg) + _WEIGHT_FLOOR
    for r in range(h - 1):
        for c in range(w - 1):
            wd[r, c] = exp_nonpositive(kd * abs(y[r + 1, c + 1] - y[r, c]) + kg) + _WEIGHT_FLOOR
            wa[r, c] = exp_nonpositive(kd * abs(y[r + 1, c] - y[r, c + 1]) + kg) + _WEIGHT_FLOOR
    deg = np.zeros((h, w))
    b[:] = 0.0
    base_h = n + (nr - 1) * w
    base_d = base_h + nr * (w - 1)
    base_a = base_d + (nr - 1) * (w - 1)
    for r in range(h - 1):
        for c in range(w):
            wt = wv[r, c]
            deg[r, c] += wt
            deg[r + 1, c] += wt
            if r == 0:
                b[inv[c]] += wt
            elif r + 1 <= nr:
                data[pos[n + (r - 1) * w + c]] = -wt
    for r in range(h):
        for c in range(w - 1):
            wt = wh[r, c]
            deg[r, c] += wt
            deg[r, c + 1] += wt
            if 1 <= r <= nr:
                data[pos[base_h + (r - 1) * (w - 1) + c]] = -wt
    for r in range(h - 1):
        for c in range(w - 1):
            wdi = wd[r, c]
            wai = wa[r, c]
            deg[r, c] += wdi
            deg[r + 1, c + 1] += wdi
            deg[r, c + 1] += wai
            deg[r + 1, c] += wai
            if r == 0:
                b[inv[c + 1]] += wdi
                b[inv[c]] += wai
            elif r + 1 <= nr:
                data[pos[base_d + (r - 1) * (w - 1) + c]] = -wdi
                data[pos[base_a + (r - 1) * (w - 1) + c]] = -wai
    for r in range(1, h - 1):
        for c in range(w):
            data[pos[(r - 1) * w + c]] = deg[r, c]


@njit(**JIT_OPTIONS, nogil=True)
def unknowns_into_map(y, inv, out):
    """``out[1:-1]`` = the solution ``y`` (elimination order) in pixel order, clipped to [0, 1]
    (the exact map lies in [0, 1]; rounding can step outside it by ~1e-16)."""
    h, w = out.shape
    for r in range(1, h - 1):
        for c in range(w):
            out[r, c] = min(max(y[inv[(r - 1) * w + c]], 0.0), 1.0)
