"""The vector intrinsics of sono_mj.simd against NumPy; its checked mode (SONO_MJ_CHECKED=1)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from sono_mj.simd import CHECKED, LANES, ld, st, vadd, vbcast, vfnma, vhsum, vload, vmul, vstore, vzero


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


# --- checked mode (SONO_MJ_CHECKED=1; fixed at import, so run in a subprocess) ------------

ROOT = Path(__file__).resolve().parents[1]
OUT_OF_RANGE = "'sono_mj.simd (SONO_MJ_CHECKED): elements (first, count) outside the array (size):'"


@pytest.mark.skipif(not CHECKED, reason="runs inside test_solver_tests_pass_in_checked_mode's subprocess")
def test_checked_mode_raises_on_a_bad_index_instead_of_touching_memory():
    """Out-of-range loads and stores raise IndexError with the offset, the count and the
    size, also deep inside the factorisation (a corrupt extend-add map)."""
    import scipy.sparse as sp

    from sono_mj.confidence import nested_dissection
    from sono_mj.multifrontal import MultifrontalCholesky
    from sono_mj.simd import JIT_OPTIONS

    @njit
    def read(a, i):
        return ld(a, i)

    @njit
    def write(a, i):
        st(a, i, 1.0)

    @njit
    def vread(a, i):
        vstore(a, 0, vload(a, i))

    @njit
    def vwrite(a, i):
        vstore(a, i, vload(a, 0))

    assert JIT_OPTIONS == {"cache": False, "boundscheck": True}
    a = np.arange(8.0)
    assert read(a, 7) == 7.0
    vread(a, 4)
    np.testing.assert_array_equal(a[:4], [4.0, 5.0, 6.0, 7.0])
    for fn, i, count in ((read, 8, 1), (read, -1, 1), (write, 8, 1), (vread, 5, 4), (vwrite, 6, 4), (vwrite, -1, 4)):
        before = a.copy()
        with pytest.raises(IndexError) as err:
            fn(a, i)
        assert str(err.value) == f"({OUT_OF_RANGE}, {i}, {count}, 8)"
        np.testing.assert_array_equal(a, before)  # nothing written
    rows, cols = 12, 10
    order, supernodes = nested_dissection(rows, cols)
    n = rows * cols
    lap = sp.diags([-np.ones(n - 1), 4.5 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]) - sp.eye(n, k=cols) - sp.eye(n, k=-cols)
    low = sp.tril(lap.tocsr()[order][:, order]).tocsc()
    low.sort_indices()
    chol = MultifrontalCholesky(low.indptr, low.indices, supernodes, parallel=False)
    chol.factor(low.data)
    chol._rel[:] = 10**6  # every update index far outside its parent front
    with pytest.raises(IndexError) as err:
        chol.factor(low.data)
    assert str(err.value).startswith(f"({OUT_OF_RANGE}, ")


@pytest.mark.skipif(CHECKED, reason="already in checked mode")
@pytest.mark.skipif(os.environ.get("SONO_MJ_TEST_CHECKED") != "1",
                    reason="opt-in (SONO_MJ_TEST_CHECKED=1): compiling every kernel bounds-checked takes ~5 min on 2 cores, half the suite's budget")
def test_solver_tests_pass_in_checked_mode():
    """This file, the multifrontal tests and the confidence tests of the multifrontal backend
    (no MONAI, no SuperLU: they run no kernel) with SONO_MJ_CHECKED=1: every load and store
    of the kernels bounds-checked, no kernel indexes outside its arrays, and a bad index
    raises (the test above)."""
    env = dict(os.environ, SONO_MJ_CHECKED="1", PYTHONPATH=str(ROOT))
    env.pop("PYTEST_ADDOPTS", None)
    tests = ["tests/test_simd.py", "tests/test_multifrontal.py", "tests/test_confidence.py", "-k",
             "not monai and not superlu"]
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", *tests], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=1800)
    tail = proc.stdout[-4000:] + proc.stderr[-2000:]
    assert proc.returncode == 0, tail
    assert " passed" in proc.stdout and " failed" not in proc.stdout, tail
    assert "runs inside test_solver_tests_pass_in_checked_mode" not in proc.stdout, tail  # the bad-index test ran
