"""Multifrontal Cholesky: solutions against SciPy/NumPy direct solvers, partitions, errors."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sono_mj.confidence import nested_dissection
from sono_mj.multifrontal import MultifrontalCholesky, NotPositiveDefiniteError

TWO_CORES = len(os.sched_getaffinity(0)) >= 2 if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1) >= 2
needs_two_cores = pytest.mark.skipif(not TWO_CORES, reason="the two-thread split needs two cores")


def grid_laplacian(rows: int, cols: int, rng: np.random.Generator, spread: float = 6.0) -> sp.csr_matrix:
    """8-connected grid Laplacian, weights spanning ``10**-spread .. 1``, plus a small diagonal."""
    ids = np.arange(rows * cols).reshape(rows, cols)
    pairs = [
        (ids[:-1, :], ids[1:, :]),
        (ids[:, :-1], ids[:, 1:]),
        (ids[:-1, :-1], ids[1:, 1:]),
        (ids[:-1, 1:], ids[1:, :-1]),
    ]
    i = np.concatenate([a.ravel() for a, _ in pairs])
    j = np.concatenate([b.ravel() for _, b in pairs])
    w = 10.0 ** rng.uniform(-spread, 0.0, i.size)
    n = rows * cols
    off = sp.coo_matrix((-w, (i, j)), shape=(n, n))
    off = off + off.T
    deg = -np.asarray(off.sum(axis=1)).ravel() + 1e-3 * rng.uniform(0.5, 1.0, n)
    return (off + sp.diags(deg)).tocsr()


def lower_csc(a: sp.spmatrix, order: np.ndarray) -> sp.csc_matrix:
    """Lower triangle of ``P A P^T`` in CSC with sorted rows (diagonal first)."""
    p = a.tocsr()[order][:, order]
    low = sp.tril(p).tocsc()
    low.sort_indices()
    return low


def check_solves(a: sp.spmatrix, order: np.ndarray, supernodes: np.ndarray, rng, **kwargs) -> MultifrontalCholesky:
    low = lower_csc(a, order)
    chol = MultifrontalCholesky(low.indptr, low.indices, supernodes, **kwargs)
    chol.factor(low.data)
    full = (a.tocsr()[order][:, order]).tocsc()
    for _ in range(2):
        b = rng.normal(size=a.shape[0])
        x = chol.solve(b)
        ref = spla.spsolve(full, b)
        assert np.abs(x - ref).max() <= 1e-9 * max(1.0, np.abs(ref).max())
        assert np.abs(full @ x - b).max() <= 1e-9 * np.abs(b).max()
    # The forward sweep fused into the factorisation: the same arithmetic, up to the
    # compiler's freedom to reassociate sums (bit-identical from run to run all the same).
    x_fused = chol.factor_solve(low.data, b)
    np.testing.assert_allclose(x_fused, x, rtol=1e-13, atol=1e-13 * np.abs(x).max())
    np.testing.assert_array_equal(chol.factor_solve(low.data, b), x_fused)
    np.testing.assert_array_equal(chol.solve(b), x)
    return chol


@pytest.mark.parametrize("shape", [(1, 1), (3, 7), (12, 9), (20, 31)])
def test_nested_dissection_grids_match_spsolve(shape):
    rng = np.random.default_rng(sum(shape))
    a = grid_laplacian(*shape, rng)
    order, supernodes = nested_dissection(*shape)
    chol = check_solves(a, order, supernodes, rng)
    assert not chol.parallel  # too small to split


@needs_two_cores
@pytest.mark.parametrize("blas_min_work", [0.0, float("inf")])  # the top front by LAPACK or by the loops
def test_two_thread_split_matches_serial_and_repeats_bit_for_bit(blas_min_work):
    rng = np.random.default_rng(7)
    shape = (46, 50)  # 2300 unknowns: above the split threshold
    a = grid_laplacian(*shape, rng)
    order, supernodes = nested_dissection(*shape)
    par = check_solves(a, order, supernodes, rng, blas_min_work=blas_min_work)
    assert par.parallel
    low = lower_csc(a, order)
    ser = MultifrontalCholesky(low.indptr, low.indices, supernodes, parallel=False, blas_min_work=blas_min_work)
    ser.factor(low.data)
    b = rng.normal(size=a.shape[0])
    x_par = par.solve(b)
    # The root sums its two subtrees' contributions in another order than the serial sweep.
    np.testing.assert_allclose(x_par, ser.solve(b), rtol=1e-12, atol=1e-12 * np.abs(x_par).max())
    for _ in range(3):  # each subtree's arithmetic is fixed, whatever the thread timing
        par.factor(low.data)
        np.testing.assert_array_equal(par.solve(b), x_par)


@pytest.mark.parametrize("blas_min_work", [0.0, float("inf")])
def test_loop_and_blas_kernels_agree(blas_min_work):
    rng = np.random.default_rng(3)
    shape = (25, 28)
    a = grid_laplacian(*shape, rng)
    order, supernodes = nested_dissection(*shape, leaf=5)
    check_solves(a, order, supernodes, rng, blas_min_work=blas_min_work)


def etree_postorder(a: np.ndarray) -> np.ndarray:
    """A post-order of the elimination tree of the dense SPD matrix ``a`` (from its Cholesky pattern)."""
    n = a.shape[0]
    low = np.abs(np.linalg.cholesky(a)) > 1e-14
    parent = np.array([next((i for i in range(j + 1, n) if low[i, j]), -1) for j in range(n)])
    children = [[] for _ in range(n)]
    for j, p in enumerate(parent):
        if p >= 0:
            children[p].append(j)
    order: list[int] = []
    stack = [(r, False) for r in reversed(np.flatnonzero(parent < 0))]
    while stack:
        v, done = stack.pop()
        if done:
            order.append(v)
            continue
        stack.append((v, True))
        stack.extend((c, False) for c in reversed(children[v]))
    return np.array(order)


def random_spd(n: int, seed: int) -> np.ndarray:
    m = sp.random(n, n, density=0.04, random_state=np.random.RandomState(seed))
    return (m @ m.T + sp.eye(n) * 0.5).toarray()


@pytest.mark.parametrize("partition", ["columns", "random", "one"])
def test_any_post_ordered_partition_is_valid(partition):
    """Random sparse SPD matrices (forests of several trees): fronts need not come from a grid."""
    rng = np.random.default_rng(11)
    n = 120
    for seed in range(4):
        dense = random_spd(n, seed)
        order = etree_postorder(dense)
        a = sp.csr_matrix(dense)
        if partition == "columns":
            supernodes = np.arange(n + 1)
        elif partition == "one":
            supernodes = np.array([0, n])
        else:  # a column and its parent (the next column) merged where they are, else single columns
            low = np.abs(np.linalg.cholesky(dense[np.ix_(order, order)])) > 1e-14
            cuts = [0]
            j = 0
            while j < n:
                j += 2 if j + 1 < n and low[j + 1, j] else 1
                cuts.append(j)
            supernodes = np.array(cuts)
            assert supernodes.size < n + 1  # some columns were merged
        low_csc = lower_csc(a, order)
        chol = MultifrontalCholesky(low_csc.indptr, low_csc.indices, supernodes)
        chol.factor(low_csc.data)
        b = rng.normal(size=n)
        x = np.empty(n)
        x[order] = chol.solve(b[order])
        np.testing.assert_allclose(x, np.linalg.solve(dense, b), rtol=1e-9, atol=1e-11)


def test_supernodes_out_of_post_order_raise():
    dense = random_spd(60, 1)
    low_csc = lower_csc(sp.csr_matrix(dense), np.arange(60))  # natural order: not a post-order here
    with pytest.raises(ValueError, match="post-order"):
        MultifrontalCholesky(low_csc.indptr, low_csc.indices, np.arange(61))


def test_flop_and_fill_figures_match_a_dense_front():
    """A single supernode is one dense Cholesky: n(n+1)/2 entries, ~n^3/3 multiply-adds."""
    n = 30
    a = sp.csr_matrix(np.eye(n) * 4 + np.diag(np.ones(n - 1), 1) + np.diag(np.ones(n - 1), -1))
    low = lower_csc(a, np.arange(n))
    chol = MultifrontalCholesky(low.indptr, low.indices, np.array([0, n]))
    assert chol.factor_nnz == n * (n + 1) // 2
    assert chol.flops == pytest.approx(2 * n**3 / 3)


def test_not_positive_definite_names_the_column():
    n = 10
    dense = np.eye(n) * 2.0
    dense[6, 6] = -1.0
    low = lower_csc(sp.csr_matrix(dense), np.arange(n))
    chol = MultifrontalCholesky(low.indptr, low.indices, np.arange(n + 1))
    with pytest.raises(NotPositiveDefiniteError, match="column 6"):
        chol.factor(low.data)
    with pytest.raises(RuntimeError, match="before a successful factor"):
        chol.solve(np.ones(n))


def test_bad_input_raises():
    a = grid_laplacian(4, 5, np.random.default_rng(0))
    order, supernodes = nested_dissection(4, 5)
    low = lower_csc(a, order)
    with pytest.raises(ValueError, match="supernodes"):
        MultifrontalCholesky(low.indptr, low.indices, np.array([0, 5, 3, 20]))
    with pytest.raises(ValueError, match="indptr"):
        MultifrontalCholesky(low.indptr[:-1], low.indices, supernodes)
    upper = sp.triu(a.tocsr()[order][:, order]).tocsc()
    upper.sort_indices()
    with pytest.raises(ValueError, match="diagonal first"):
        MultifrontalCholesky(upper.indptr, upper.indices, supernodes)
    chol = MultifrontalCholesky(low.indptr, low.indices, supernodes)
    with pytest.raises(ValueError, match="expected"):
        chol.factor(low.data[:-1])
    bad = low.data.copy()
    bad[5] = np.nan
    with pytest.raises(ValueError, match="value 5 is nan"):
        chol.factor(bad)
    chol.factor(low.data)
    with pytest.raises(ValueError, match="expected shape"):
        chol.solve(np.ones(3))


def test_pickles_without_its_thread_pool():
    rng = np.random.default_rng(5)
    shape = (46, 50)
    a = grid_laplacian(*shape, rng)
    order, supernodes = nested_dissection(*shape)
    chol = check_solves(a, order, supernodes, rng)
    clone = pickle.loads(pickle.dumps(chol))
    b = rng.normal(size=a.shape[0])
    np.testing.assert_array_equal(clone.solve(b), chol.solve(b))


@needs_two_cores
def test_a_forked_child_gets_its_own_worker_thread():
    """After fork the inherited executor has no thread; the child must not wait on it forever."""
    import multiprocessing as mp

    rng = np.random.default_rng(8)
    shape = (46, 50)
    a = grid_laplacian(*shape, rng)
    order, supernodes = nested_dissection(*shape)
    chol = check_solves(a, order, supernodes, rng)  # the parent's pool exists now
    assert chol.parallel
    low = lower_csc(a, order)
    b = rng.normal(size=a.shape[0])
    chol.factor(low.data)
    expected = chol.solve(b)
    _FORKED["chol"] = chol  # reached through the forked memory image, not pickled
    try:
        with mp.get_context("fork").Pool(1) as pool:
            got = pool.apply_async(_factor_and_solve_inherited, (low.data, b)).get(timeout=30)
    finally:
        _FORKED.clear()
    np.testing.assert_array_equal(got, expected)


_FORKED: dict = {}


def _factor_and_solve_inherited(data, b):
    chol = _FORKED["chol"]
    chol.factor(data)
    return chol.solve(b)
