"""The vector intrinsics of sono_mj.simd against NumPy."""

from __future__ import annotations

import numpy as np
from numba import njit

from sono_mj.simd import LANES, ld, st, vadd, vbcast, vfnma, vhsum, vload, vmul, vstore, vzero


@njit(cache=False)
def _combine(a, b, out, i, j, c):
    # out[0:L] = b[j:j+L] - c * a[i:i+L];  out[L:2L] = (a + b) * c;  returns sum(a[i:i+L])
    x = vload(a, i)
    y = vload(b, j)
    vstore(out, 0, vfnma(vbcast(c), x, y))
    vstore(out, LANES, vmul(vadd(x, y), vbcast(c)))
    vstore(out, 2 * LANES, vzero())
    return vhsum(x)


@njit(cache=False)
def _scalar(a, i, out, k):
    st(out, k, ld(a, i) * 2.0)
    return ld(a, i + 1)


def test_vector_operations_match_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=13)
    b = rng.normal(size=11)
    out = np.full(3 * LANES, np.nan)
    for i, j in [(0, 0), (3, 5), (9, 7)]:  # unaligned offsets too
        total = _combine(a, b, out, i, j, 1.5)
        np.testing.assert_allclose(out[:LANES], b[j: j + LANES] - 1.5 * a[i: i + LANES], rtol=1e-15)
        np.testing.assert_allclose(out[LANES: 2 * LANES], (a[i: i + LANES] + b[j: j + LANES]) * 1.5, rtol=1e-15)
        assert np.all(out[2 * LANES:] == 0.0)
        assert abs(total - a[i: i + LANES].sum()) <= 1e-15 * np.abs(a).sum()


def test_scalar_access_reads_and_writes_one_element():
    a = np.arange(6.0)
    out = np.zeros(4)
    assert _scalar(a, 2, out, 3) == 3.0
    np.testing.assert_array_equal(out, [0.0, 0.0, 0.0, 4.0])
    ints = np.arange(5, dtype=np.int32)

    @njit(cache=False)
    def read_int(x, i):
        return ld(x, i)

    assert read_int(ints, 4) == 4


def test_reductions_and_lane_wise_min_max_abs():
    from sono_mj.simd import vabs, vhmax, vhmin, vmax, vmin, vsub

    @njit(cache=False)
    def run(a, b, out):
        x = vload(a, 0)
        y = vload(b, 0)
        vstore(out, 0, vabs(vsub(x, y)))
        vstore(out, LANES, vmax(x, y))
        vstore(out, 2 * LANES, vmin(x, y))
        return vhmax(x), vhmin(x)

    rng = np.random.default_rng(3)
    a = rng.normal(size=LANES)
    b = rng.normal(size=LANES)
    out = np.empty(3 * LANES)
    hi, lo = run(a, b, out)
    np.testing.assert_array_equal(out[:LANES], np.abs(a - b))
    np.testing.assert_array_equal(out[LANES: 2 * LANES], np.maximum(a, b))
    np.testing.assert_array_equal(out[2 * LANES:], np.minimum(a, b))
    assert (hi, lo) == (a.max(), a.min())
