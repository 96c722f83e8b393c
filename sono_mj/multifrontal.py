"""Multifrontal supernodal Cholesky factorisation for a fixed sparsity pattern.

For a symmetric positive definite ``A`` whose pattern is fixed and whose values change
(the confidence-map system of every image of one shape), :class:`MultifrontalCholesky`
does the symbolic work once and each numeric factorisation ``A = L L^T`` and solve in
compiled code (numba), the dense kernels written on explicit 4-lane vectors
(:mod:`sono_mj.simd`); only fronts above ``blas_min_work`` multiply-adds go to BLAS/LAPACK
(SciPy's ``cython_blas``/``cython_lapack``, the OpenBLAS SciPy ships), which on the
confidence grids means none at 150 x 150 and the top few at 300 x 300.

The method (Duff & Reid 1983; Liu, SIAM Review 34(1), 1992). The columns, already in
elimination order, are partitioned into *supernodes* ``S_t`` = ``[start_t, end_t)`` of
consecutive columns eliminated together (a nested-dissection separator, or a leaf box).
Let ``R_t`` be the rows ``>= end_t`` that column block ``S_t`` couples to after the
elimination of all earlier supernodes: ``R_t = (rows(A[:, S_t]) U  U_{c child of t} R_c)
\\ [0, end_t)``. The parent of ``t`` is the supernode owning ``min R_t``; supernodes in
elimination order are a post-order of this assembly tree. Supernode ``t`` owns the dense
*frontal matrix* ``F_t`` on the index list ``S_t ++ R_t``:

    F_t = A[S_t ++ R_t, S_t]  (+) sum over children c of  U_c  (extend-add),

and a partial factorisation

    F_t = [[F11, F21^T], [F21, F22]]:   L11 = chol(F11),   L21 = F21 L11^{-T},
    U_t = F22 - L21 L21^T,

gives the columns ``S_t`` of ``L`` (``[L11; L21]``) and the update matrix ``U_t`` that the
parent absorbs. Only lower triangles are ever read (the four-column update also writes a
few entries just above the diagonal, into storage that is not used).

Storage. Front ``t`` is split into its *panel*, the columns ``S_t`` (``F11`` and ``F21``),
kept where they stay as part of ``L``, and its *update block* ``F22`` (``|R_t|^2``), kept on
a stack. Both are allocated (zeroed, ``A``'s entries added) when the first supernode of
``t``'s subtree comes up, outermost ancestor first; the blocks of the fronts on the path
from the current supernode to the root are then the top of the stack, and a finished
front adds ``U_t`` straight into its parent's panel and block, which lie just below.
A panel of ``s`` columns is a row-major ``(s, m)`` buffer with ``P[j, i] = F[i, j]`` for
``i >= j`` (``F`` column-major, as BLAS wants it; column ``j`` is a contiguous row), a
block likewise ``(r, r)``.

Solves run the same tree: ``L y = b`` in elimination order (per supernode: a triangular
solve with ``L11``, then ``y[R_t] -= L21 y[S_t]``), ``L^T x = y`` in reverse.
:meth:`MultifrontalCholesky.factor_solve` does each front's forward step right after
its factorisation, while its panel is still in cache.

Kernels. A front's partial factorisation is right-looking by blocks of four pivot
columns, the trailing columns updated four at a time (each pivot vector loaded once
for four columns). The extend-add scatters entry by entry through the relative
indices (cheaper, measured, than adding the runs of consecutive positions as vector
pieces at these sizes).

Checking. Every compiled function here takes :data:`sono_mj.simd.JIT_OPTIONS`: with
``SONO_MJ_CHECKED=1`` each load and store is bounds-checked and raises IndexError (see
:mod:`sono_mj.simd`); by default they are bare and the builds are cached on disk.

Threads. Under a root with two children (nested dissection's top separator) the two
subtrees share nothing until the root: the first is factored (and swept) on a worker
thread while the caller does the second, each on its own stack; the root is assembled
from both. Each subtree's arithmetic is fixed, so results do not depend on the timing.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from llvmlite import binding as llvm_binding
from numba import njit, types
from numba.extending import get_cython_function_address
from threadpoolctl import ThreadpoolController

from sono_mj.exceptions import NotPositiveDefiniteError
from sono_mj.simd import JIT_OPTIONS
from sono_mj.simd import LANES as _W
from sono_mj.simd import ld, st, vbcast, vfnma, vhsum, vload, vmul, vstore, vzero

__all__ = ["MultifrontalCholesky", "NotPositiveDefiniteError"]


def _blas_symbol(module: str, name: str, nargs: int) -> types.ExternalFunction:
    """SciPy's LAPACK/BLAS routine ``name`` as a function compiled code calls by symbol.

    The routine's address is registered with LLVM under ``sono_mj_<name>``; calling it
    by that name (rather than through a ctypes pointer baked into the code) lets numba
    cache the compiled functions on disk. Fortran convention: every argument a pointer,
    passed here as an address (``array.ctypes.data``).
    """
    symbol = f"sono_mj_{name}"
    llvm_binding.add_symbol(symbol, get_cython_function_address(module, name))
    return types.ExternalFunction(symbol, types.void(*([types.uintp] * nargs)))


_dpotrf = _blas_symbol("scipy.linalg.cython_lapack", "dpotrf", 5)
_dtrsm = _blas_symbol("scipy.linalg.cython_blas", "dtrsm", 11)
_dsyrk = _blas_symbol("scipy.linalg.cython_blas", "dsyrk", 10)

# Reassociation and contraction (FMA) let the compiler vectorise sums; no 'nnan'/'ninf',
# so a NaN pivot is still caught.
_FAST = {"reassoc", "contract", "arcp", "nsz"}

# One BLAS thread per calling thread while factoring: OpenBLAS serialises concurrent callers
# that use its own thread pool, and its idle threads spin on the cores the solves need.
_BLAS_THREADS = ThreadpoolController()

# Fronts whose partial factorisation costs fewer multiply-adds than this use the compiled
# loops, larger ones LAPACK/BLAS: the loops beat OpenBLAS's single-threaded dpotrf/dtrsm/
# dsyrk on every front of the 150 x 150 grid, so there none uses BLAS; at 300 x 300 the
# crossover lies between 1e6 and 3e6 (docs/confidence.md).
_BLAS_MIN_WORK = 3e6
# Below this many unknowns the two-thread split costs more than it saves.
_PARALLEL_MIN_N = 2000


# --- vector helpers (offsets into one storage array; no slices, see sono_mj.simd) ---------


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST, inline="always")
def _zero(a, o, n):
    """``a[o : o + n] = 0``."""
    z = vzero()
    i = 0
    while i + _W <= n:
        vstore(a, o + i, z)
        i += _W
    while i < n:
        st(a, o + i, 0.0)
        i += 1


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST, inline="always")
def _scale(a, o, c, n):
    """``a[o : o + n] *= c``."""
    cv = vbcast(c)
    i = 0
    while i + _W <= n:
        vstore(a, o + i, vmul(cv, vload(a, o + i)))
        i += _W
    while i < n:
        st(a, o + i, c * ld(a, o + i))
        i += 1


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST, inline="always")
def _axpy(dst, d0, src, s0, c, n):
    """``dst[d0 : d0 + n] -= c * src[s0 : s0 + n]``."""
    cv = vbcast(c)
    i = 0
    while i + _W <= n:
        vstore(dst, d0 + i, vfnma(cv, vload(src, s0 + i), vload(dst, d0 + i)))
        i += _W
    while i < n:
        st(dst, d0 + i, ld(dst, d0 + i) - c * ld(src, s0 + i))
        i += 1


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST, inline="always")
def _dot(a, ao, b, bo, n):
    """``a[ao : ao + n] . b[bo : bo + n]``."""
    acc = vzero()
    i = 0
    while i + _W <= n:
        acc = vfnma(vload(a, ao + i), vload(b, bo + i), acc)
        i += _W
    t = -vhsum(acc)
    while i < n:
        t += ld(a, ao + i) * ld(b, bo + i)
        i += 1
    return t


# --- dense kernels of one front ------------------------------------------------------------


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST, inline="always")
def _rank4_column(dst, d0, p, b0, b1, b2, b3, z1, z2, z3, jc, js, n):
    """``dst[d0 + i] -= sum_c z_c p[b_c + jc] p[b_c + js + i]`` for ``i < n`` (``z_0 = 1``).

    Trailing column ``jc``, rows ``js ..``, of a rank-4 update by the pivot columns at
    ``b_c``; a pivot block of fewer than four columns passes ``z_c = 0`` (``b_c = b_0``).
    """
    a0 = ld(p, b0 + jc)
    a1 = z1 * ld(p, b1 + jc)
    a2 = z2 * ld(p, b2 + jc)
    a3 = z3 * ld(p, b3 + jc)
    c0 = vbcast(a0)
    c1 = vbcast(a1)
    c2 = vbcast(a2)
    c3 = vbcast(a3)
    i = 0
    while i + _W <= n:
        x = vload(dst, d0 + i)
        x = vfnma(c0, vload(p, b0 + js + i), x)
        x = vfnma(c1, vload(p, b1 + js + i), x)
        x = vfnma(c2, vload(p, b2 + js + i), x)
        x = vfnma(c3, vload(p, b3 + js + i), x)
        vstore(dst, d0 + i, x)
        i += _W
    while i < n:
        q = a0 * ld(p, b0 + js + i) + a1 * ld(p, b1 + js + i) + a2 * ld(p, b2 + js + i) + a3 * ld(p, b3 + js + i)
        st(dst, d0 + i, ld(dst, d0 + i) - q)
        i += 1


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST, inline="always")
def _rank4_tile(dst, d0, ldd, p, b0, b1, b2, b3, z1, z2, z3, j, n):
    """:func:`_rank4_column` for the four trailing columns ``j .. j+3`` in one pass.

    Column ``j + c`` is updated from row ``j`` (at ``dst[d0 + c * ldd]``), so rows
    ``j .. j+c-1`` of it, above its diagonal, are written too: they are unused storage
    (the upper triangle of a front is never read). Each pivot vector is loaded once
    for the four columns.
    """
    e0 = d0
    e1 = d0 + ldd
    e2 = d0 + 2 * ldd
    e3 = d0 + 3 * ldd
    a00 = vbcast(ld(p, b0 + j))
    a01 = vbcast(z1 * ld(p, b1 + j))
    a02 = vbcast(z2 * ld(p, b2 + j))
    a03 = vbcast(z3 * ld(p, b3 + j))
    a10 = vbcast(ld(p, b0 + j + 1))
    a11 = vbcast(z1 * ld(p, b1 + j + 1))
    a12 = vbcast(z2 * ld(p, b2 + j + 1))
    a13 = vbcast(z3 * ld(p, b3 + j + 1))
    a20 = vbcast(ld(p, b0 + j + 2))
    a21 = vbcast(z1 * ld(p, b1 + j + 2))
    a22 = vbcast(z2 * ld(p, b2 + j + 2))
    a23 = vbcast(z3 * ld(p, b3 + j + 2))
    a30 = vbcast(ld(p, b0 + j + 3))
    a31 = vbcast(z1 * ld(p, b1 + j + 3))
    a32 = vbcast(z2 * ld(p, b2 + j + 3))
    a33 = vbcast(z3 * ld(p, b3 + j + 3))
    i = 0
    while i + _W <= n:
        s0 = vload(p, b0 + j + i)
        s1 = vload(p, b1 + j + i)
        s2 = vload(p, b2 + j + i)
        s3 = vload(p, b3 + j + i)
        x = vload(dst, e0 + i)
        x = vfnma(a03, s3, vfnma(a02, s2, vfnma(a01, s1, vfnma(a00, s0, x))))
        vstore(dst, e0 + i, x)
        x = vload(dst, e1 + i)
        x = vfnma(a13, s3, vfnma(a12, s2, vfnma(a11, s1, vfnma(a10, s0, x))))
        vstore(dst, e1 + i, x)
        x = vload(dst, e2 + i)
        x = vfnma(a23, s3, vfnma(a22, s2, vfnma(a21, s1, vfnma(a20, s0, x))))
        vstore(dst, e2 + i, x)
        x = vload(dst, e3 + i)
        x = vfnma(a33, s3, vfnma(a32, s2, vfnma(a31, s1, vfnma(a30, s0, x))))
        vstore(dst, e3 + i, x)
        i += _W
    if i < n:
        for c in range(4):
            _rank4_column(dst, d0 + c * ldd + i, p, b0, b1, b2, b3, z1, z2, z3, j + c, j + i, n - i)


@njit(**JIT_OPTIONS, nogil=True)
def _partial_factor_blas(lstore, po, arena, bo, m, s, chars, ints, alpha):
    """``dpotrf`` on F11, ``dtrsm`` for L21 (both in the panel), ``dsyrk`` into the block.

    The panel starts at ``lstore[po]``, the block at ``arena[bo]``. Returns 0, or the
    1-based column of ``S`` whose pivot was not positive.
    """
    r = m - s
    ints[0] = s
    ints[1] = m
    ints[2] = max(r, 1)
    # chars: L, R, T, N
    ch = chars.ctypes.data
    it = ints.ctypes.data
    al = alpha.ctypes.data
    p0 = lstore.ctypes.data + 8 * po
    _dpotrf(ch, it, p0, it + 4, it + 12)
    if ints[3] != 0:
        return ints[3]
    if r > 0:
        alpha[0] = 1.0
        alpha[1] = -1.0
        # L21 := F21 L11^{-T}: side R, uplo L, trans T, diag N; B is r x s at F[s, 0].
        _dtrsm(ch + 1, ch, ch + 2, ch + 3, it + 8, it, al, p0, it + 4, p0 + 8 * s, it + 4)
        # U := F22 - L21 L21^T (lower): uplo L, trans N, n = r, k = s; U is the block (ld r).
        _dsyrk(ch, ch + 3, it + 8, it, al + 8, p0 + 8 * s, it + 4, al, arena.ctypes.data + 8 * bo, it + 8)
    return 0


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST)
def _partial_factor_loops(lstore, po, arena, bo, m, s):
    """The same as :func:`_partial_factor_blas` in compiled loops (small fronts).

    Right-looking, four pivot columns at a time: the four are factored among
    themselves, then the trailing columns get their rank-4 update, four columns per
    pass (:func:`_rank4_tile`), the panel's columns in the panel and the update
    block's in the block.
    """
    r = m - s
    k0 = 0
    while k0 < s:
        kb = min(4, s - k0)
        for k in range(k0, k0 + kb):
            pk = po + k * m
            d = ld(lstore, pk + k)
            if not d > 0.0:
                return k + 1
            d = np.sqrt(d)
            st(lstore, pk + k, d)
            _scale(lstore, pk + k + 1, 1.0 / d, m - k - 1)
            for j in range(k + 1, k0 + kb):
                _axpy(lstore, po + j * m + j, lstore, pk + j, ld(lstore, pk + j), m - j)
        j1 = k0 + kb
        b0 = po + k0 * m
        b1 = b0 + m if kb > 1 else b0
        b2 = b0 + 2 * m if kb > 2 else b0
        b3 = b0 + 3 * m if kb > 3 else b0
        z1 = 1.0 if kb > 1 else 0.0
        z2 = 1.0 if kb > 2 else 0.0
        z3 = 1.0 if kb > 3 else 0.0
        j = j1
        while j + 4 <= s:
            _rank4_tile(lstore, po + j * m + j, m, lstore, b0, b1, b2, b3, z1, z2, z3, j, m - j)
            j += 4
        while j < s:
            _rank4_column(lstore, po + j * m + j, lstore, b0, b1, b2, b3, z1, z2, z3, j, j, m - j)
            j += 1
        j = max(j1, s)
        while j + 4 <= m:
            _rank4_tile(arena, bo + (j - s) * (r + 1), r, lstore, b0, b1, b2, b3, z1, z2, z3, j, m - j)
            j += 4
        while j < m:
            _rank4_column(arena, bo + (j - s) * (r + 1), lstore, b0, b1, b2, b3, z1, z2, z3, j, j, m - j)
            j += 1
        k0 += kb
    return 0


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST)
def _assemble(data, indptr, orig_off, st_, s, m, lstore, po, arena, bo):
    """Zero a front's panel (``s x m`` at ``lstore[po]``) and block (``r x r`` at
    ``arena[bo]``), each in one pass (unused upper triangles included: fewer, longer
    loops), then add A's columns ``st_ : st_ + s``."""
    r = m - s
    _zero(lstore, po, s * m)
    _zero(arena, bo, r * r)
    for e in range(indptr[st_], indptr[st_ + s]):
        o = po + orig_off[e]
        st(lstore, o, ld(lstore, o) + ld(data, e))


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST)
def _extend_add(child, co, rc, rel, ro, lstore, ppo, parena, pbo, mp, sp_):
    """Add an update block (``rc x rc`` at ``child[co]``, lower triangle) into the parent front.

    ``rel[ro + a]`` is the parent position of update index ``a``. Parent column ``j``
    lives in the panel (``j < sp_``, at ``lstore[ppo]``) or in the block (row ``j - sp_``,
    at ``parena[pbo]``); in both, parent row ``i`` of column ``j`` is at ``base_j + i``, so
    entry ``(b, a)`` goes to ``base_rel[a] + rel[b]``. Entry by entry: the update indices
    do fall in runs of consecutive parent positions, but adding the runs as vector
    pieces measured 2-3x slower than this loop (1.7-2.9 cycles per entry).
    """
    rp = mp - sp_
    for a in range(rc):
        j = rel[ro + a]
        u = co + a * rc
        if j < sp_:
            base = ppo + j * mp
            for b in range(a, rc):
                o = base + rel[ro + b]
                st(lstore, o, ld(lstore, o) + ld(child, u + b))
        else:
            base = pbo + (j - sp_) * rp - sp_
            for b in range(a, rc):
                o = base + rel[ro + b]
                st(parena, o, ld(parena, o) + ld(child, u + b))


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST)
def _factor_range(lo, hi, data, indptr, orig_off, sn_start, fr_ptr, parent, alloc_ptr, alloc, rel_ptr, rel,
                  use_blas, l_ptr, lstore, arena, slot_off, fused, y, fronts, tmp):
    """Factor supernodes ``lo .. hi-1`` (a union of whole subtrees); with ``fused``, also
    ``y <- L^{-1} y`` on them, each front's step right after its factorisation, while its
    panel is in cache (:func:`_forward_front`).

    Front ``t`` is its panel (columns ``S_t`` of ``L``, in ``lstore``) and its update
    block (in ``arena``). Both are allocated and assembled when the first supernode of
    ``t``'s subtree comes up (outermost ancestor first), so the blocks of the current
    root path sit on a stack and a finished front adds its update straight into its
    parent, which is allocated already. A front whose parent is outside the range keeps
    its block on the stack. Returns 0 or the failing (1-based) column.
    """
    chars = np.array([ord("L"), ord("R"), ord("T"), ord("N")], dtype=np.uint8)
    ints = np.zeros(4, dtype=np.int32)
    alpha = np.zeros(2)
    sp = 0
    top = 0
    for k in range(lo, hi):
        for q in range(alloc_ptr[k], alloc_ptr[k + 1]):
            a = alloc[q]
            if a >= hi:
                continue
            sa = sn_start[a + 1] - sn_start[a]
            ma = fr_ptr[a + 1] - fr_ptr[a]
            ra = ma - sa
            slot_off[sp] = top
            sp += 1
            _assemble(data, indptr, orig_off, sn_start[a], sa, ma, lstore, l_ptr[a], arena, top)
            top += ra * ra
        st_ = sn_start[k]
        s = sn_start[k + 1] - st_
        m = fr_ptr[k + 1] - fr_ptr[k]
        r = m - s
        bo = slot_off[sp - 1]
        if use_blas[k]:
            fail = _partial_factor_blas(lstore, l_ptr[k], arena, bo, m, s, chars, ints, alpha)
        else:
            fail = _partial_factor_loops(lstore, l_ptr[k], arena, bo, m, s)
        if fail != 0:
            return st_ + fail
        if fused:
            _forward_front(y, k, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp)
        p = parent[k]
        if p >= lo and p < hi:
            sp_ = sn_start[p + 1] - sn_start[p]
            mp = fr_ptr[p + 1] - fr_ptr[p]
            _extend_add(arena, bo, r, rel, rel_ptr[k], lstore, l_ptr[p], arena, slot_off[sp - 2], mp, sp_)
            sp -= 1
            top = bo
    return 0


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST)
def _factor_root(root, data, indptr, orig_off, sn_start, fr_ptr, rel_ptr, rel, l_ptr, lstore, block_a, ca, block_b, cb,
                 use_blas, fused, y, fronts, tmp):
    """Assemble the root (no update block) from A and the update blocks of its two
    subtrees' roots ``ca``/``cb`` (each at the start of its own arena), then factor it
    (and, with ``fused``, do its forward substitution step)."""
    chars = np.array([ord("L"), ord("R"), ord("T"), ord("N")], dtype=np.uint8)
    ints = np.zeros(4, dtype=np.int32)
    alpha = np.zeros(2)
    st_ = sn_start[root]
    s = sn_start[root + 1] - st_
    m = fr_ptr[root + 1] - fr_ptr[root]
    po = l_ptr[root]
    empty = np.zeros(1)
    _assemble(data, indptr, orig_off, st_, s, m, lstore, po, empty, 0)
    for ch, buf in ((ca, block_a), (cb, block_b)):
        rc = fr_ptr[ch + 1] - fr_ptr[ch] - (sn_start[ch + 1] - sn_start[ch])
        _extend_add(buf, 0, rc, rel, rel_ptr[ch], lstore, po, empty, 0, m, s)
    if use_blas:
        fail = _partial_factor_blas(lstore, po, empty, 0, m, s, chars, ints, alpha)
    else:
        fail = _partial_factor_loops(lstore, po, empty, 0, m, s)
    if fail != 0:
        return st_ + fail
    if fused:
        _forward_front(y, root, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp)
    return 0


@njit(**JIT_OPTIONS, nogil=True, inline="always")
def _front_layout(t, sn_start, fr_ptr, l_ptr):
    """Front ``t``'s first column, ``s``, ``m``, ``r``, its panel's offset in the factor
    storage and the position of its rows ``R_t`` in ``fronts``."""
    st_ = sn_start[t]
    s = sn_start[t + 1] - st_
    m = fr_ptr[t + 1] - fr_ptr[t]
    return st_, s, m, m - s, l_ptr[t], fr_ptr[t] + s


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST, inline="always")
def _forward_front(y, t, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp):
    """The forward substitution step of supernode ``t``: ``y_S <- L11^{-1} y_S`` column by
    column, then ``u = L21 y_S`` (four columns per pass over ``u``) and ``y[R] -= u``."""
    st_, s, m, r, po, f0 = _front_layout(t, sn_start, fr_ptr, l_ptr)
    for j in range(s):
        pj = po + j * m
        xj = ld(y, st_ + j) / ld(lstore, pj + j)
        st(y, st_ + j, xj)
        _axpy(y, st_ + j + 1, lstore, pj + j + 1, xj, s - j - 1)
    _zero(tmp, 0, r)
    j = 0
    while j + 4 <= s:
        p0 = po + j * m + s
        x0 = vbcast(ld(y, st_ + j))
        x1 = vbcast(ld(y, st_ + j + 1))
        x2 = vbcast(ld(y, st_ + j + 2))
        x3 = vbcast(ld(y, st_ + j + 3))
        i = 0
        while i + _W <= r:
            v = vload(tmp, i)
            v = vfnma(x0, vload(lstore, p0 + i), v)
            v = vfnma(x1, vload(lstore, p0 + m + i), v)
            v = vfnma(x2, vload(lstore, p0 + 2 * m + i), v)
            v = vfnma(x3, vload(lstore, p0 + 3 * m + i), v)
            vstore(tmp, i, v)
            i += _W
        for jj in range(j, j + 4):
            _axpy(tmp, i, lstore, po + jj * m + s + i, ld(y, st_ + jj), r - i)
        j += 4
    while j < s:
        _axpy(tmp, 0, lstore, po + j * m + s, ld(y, st_ + j), r)
        j += 1
    for i in range(r):
        q = fronts[f0 + i]
        st(y, q, ld(y, q) + ld(tmp, i))


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST)
def _forward(y, lo, hi, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp):
    """``y <- L^{-1} y`` restricted to the supernodes ``lo .. hi-1`` (elimination order)."""
    for t in range(lo, hi):
        _forward_front(y, t, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp)


@njit(**JIT_OPTIONS, nogil=True, fastmath=_FAST)
def _backward(y, lo, hi, sn_start, fr_ptr, fronts, l_ptr, lstore, tmp):
    """``y <- L^{-T} y`` restricted to the supernodes ``hi-1 .. lo`` (reverse order).

    Per supernode: gather ``y[R]``, ``y_S -= L21^T y[R]`` (dot products, four columns per
    pass over ``y[R]``), then ``y_S <- L11^{-T} y_S`` from the last column back.
    """
    for t in range(hi - 1, lo - 1, -1):
        st_, s, m, r, po, f0 = _front_layout(t, sn_start, fr_ptr, l_ptr)
        for i in range(r):
            st(tmp, i, ld(y, fronts[f0 + i]))
        j = 0
        while j + 4 <= s:
            p0 = po + j * m + s
            a0 = vzero()
            a1 = vzero()
            a2 = vzero()
            a3 = vzero()
            i = 0
            while i + _W <= r:
                v = vload(tmp, i)
                a0 = vfnma(v, vload(lstore, p0 + i), a0)
                a1 = vfnma(v, vload(lstore, p0 + m + i), a1)
                a2 = vfnma(v, vload(lstore, p0 + 2 * m + i), a2)
                a3 = vfnma(v, vload(lstore, p0 + 3 * m + i), a3)
                i += _W
            # a_c holds minus the partial dot products
            st(y, st_ + j, ld(y, st_ + j) + vhsum(a0) - _dot(lstore, p0 + i, tmp, i, r - i))
            st(y, st_ + j + 1, ld(y, st_ + j + 1) + vhsum(a1) - _dot(lstore, p0 + m + i, tmp, i, r - i))
            st(y, st_ + j + 2, ld(y, st_ + j + 2) + vhsum(a2) - _dot(lstore, p0 + 2 * m + i, tmp, i, r - i))
            st(y, st_ + j + 3, ld(y, st_ + j + 3) + vhsum(a3) - _dot(lstore, p0 + 3 * m + i, tmp, i, r - i))
            j += 4
        while j < s:
            st(y, st_ + j, ld(y, st_ + j) - _dot(lstore, po + j * m + s, tmp, 0, r))
            j += 1
        for j in range(s - 1, -1, -1):
            pj = po + j * m
            xj = (ld(y, st_ + j) - _dot(lstore, pj + j + 1, y, st_ + j + 1, s - j - 1)) / ld(lstore, pj + j)
            st(y, st_ + j, xj)


class MultifrontalCholesky:
    """``A = L L^T`` for SPD matrices of one fixed lower-triangular pattern.

    Args:
        indptr, indices: the lower triangle (diagonal included) of ``A`` in CSC form, rows
            sorted within each column, columns already in elimination order.
        supernodes: ``(k + 1,)`` increasing column boundaries, ``0 .. n``: supernode ``t``
            is the columns ``supernodes[t] : supernodes[t + 1]``. Any partition into
            consecutive columns whose assembly tree they visit in post-order is valid
            (nested dissection gives one); its separators and leaf boxes make the fronts
            dense and few.
        blas_min_work: fronts of fewer multiply-adds use compiled loops, the others BLAS.
        parallel: factor and solve the two subtrees under a two-child root in two
            threads (when there are at least ``_PARALLEL_MIN_N`` unknowns and the
            process may run on two cores or more).

    Construction does the symbolic analysis (fronts, assembly tree, extend-add maps,
    storage); :meth:`factor` takes the values in the CSC order of ``indices`` and
    :meth:`solve` solves with the last factorisation.

    Raises:
        ValueError: malformed pattern or supernode partition, or supernodes that are not
            in post-order.
    """

    def __init__(
        self,
        indptr: np.ndarray,
        indices: np.ndarray,
        supernodes: np.ndarray,
        blas_min_work: float = _BLAS_MIN_WORK,
        parallel: bool = True,
    ) -> None:
        indptr = np.ascontiguousarray(indptr, dtype=np.int64)
        indices = np.ascontiguousarray(indices, dtype=np.int64)
        sn = np.ascontiguousarray(supernodes, dtype=np.int64)
        n = indptr.size - 1
        if n < 1 or indptr[0] != 0 or indptr[-1] != indices.size or np.any(np.diff(indptr) < 1):
            raise ValueError("MultifrontalCholesky: indptr must start at 0, end at nnz and give every column its diagonal")
        if sn.size < 2 or sn[0] != 0 or sn[-1] != n or np.any(np.diff(sn) < 1):
            raise ValueError(f"MultifrontalCholesky: supernodes must increase strictly from 0 to n={n}")
        cols = np.repeat(np.arange(n), np.diff(indptr))
        if np.any(indices[indptr[:-1]] != np.arange(n)) or np.any(indices < cols):
            raise ValueError("MultifrontalCholesky: each column must hold its diagonal first and only rows below it")
        nsn = sn.size - 1
        owner = np.repeat(np.arange(nsn), np.diff(sn))
        structs: list[np.ndarray] = [None] * nsn  # type: ignore[list-item]
        children: list[list[int]] = [[] for _ in range(nsn)]
        parent = np.full(nsn, -1, dtype=np.int64)
        for t in range(nsn):
            st, en = int(sn[t]), int(sn[t + 1])
            parts = [indices[indptr[st]: indptr[en]]] + [structs[ch] for ch in children[t]]
            rows = np.unique(np.concatenate(parts))
            rows = rows[rows >= en]
            structs[t] = rows
            if rows.size:
                p = int(owner[rows[0]])
                parent[t] = p
                children[p].append(t)
        fronts = [np.concatenate([np.arange(sn[t], sn[t + 1]), structs[t]]) for t in range(nsn)]
        fr_ptr = np.zeros(nsn + 1, dtype=np.int64)
        fr_ptr[1:] = np.cumsum([f.size for f in fronts])
        sizes = np.diff(sn)
        m_all = np.diff(fr_ptr)
        r_all = m_all - sizes
        # Extend-add maps: the parent position of each update index.
        rel_ptr = np.zeros(nsn + 1, dtype=np.int64)
        rel_ptr[1:] = np.cumsum(r_all)
        rel = np.zeros(int(rel_ptr[-1]), dtype=np.int64)
        for t in range(nsn):
            p = parent[t]
            if p >= 0:
                pos = np.searchsorted(fronts[p], structs[t])
                if not np.array_equal(fronts[p][pos], structs[t]):  # pragma: no cover - invariant
                    raise AssertionError("front of a child not contained in its parent's front")
                rel[rel_ptr[t]: rel_ptr[t + 1]] = pos
        # Offsets of the original entries inside their panels.
        orig_off = np.empty(indices.size, dtype=np.int64)
        for t in range(nsn):
            st, en = int(sn[t]), int(sn[t + 1])
            e0, e1 = indptr[st], indptr[en]
            pos = np.searchsorted(fronts[t], indices[e0:e1])
            orig_off[e0:e1] = (cols[e0:e1] - st) * m_all[t] + pos
        # A front is allocated when the first supernode of its subtree comes up, outermost first.
        first = np.arange(nsn)
        for t in range(nsn):
            if parent[t] >= 0:
                first[parent[t]] = min(first[parent[t]], first[t])
        subtree = np.ones(nsn, dtype=np.int64)
        for t in range(nsn):
            if parent[t] >= 0:
                subtree[parent[t]] += subtree[t]
        bad = np.flatnonzero(np.arange(nsn) - first + 1 != subtree)
        if bad.size:
            raise ValueError(
                "MultifrontalCholesky: the supernodes are not a post-order of their assembly tree (the subtree "
                f"of supernode {int(bad[0])} is not contiguous); order the columns by a post-order, as nested "
                "dissection does"
            )
        alloc_order = np.lexsort((-np.arange(nsn), first))
        alloc_ptr = np.zeros(nsn + 1, dtype=np.int64)
        alloc_ptr[1:] = np.cumsum(np.bincount(first, minlength=nsn))
        # Two-way parallelism: the root's two subtrees are independent.
        roots = np.flatnonzero(parent < 0)
        split = None
        two_cores = len(os.sched_getaffinity(0)) >= 2 if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1) >= 2
        if parallel and two_cores and roots.size == 1 and len(children[roots[0]]) == 2 and n >= _PARALLEL_MIN_N:
            ca, cb = sorted(children[roots[0]])
            if first[ca] == 0 and first[cb] == ca + 1 and cb + 1 == roots[0] == nsn - 1:
                split = (int(ca), int(cb), int(roots[0]))
        ranges = [(0, split[0] + 1), (split[0] + 1, split[1] + 1)] if split else [(0, nsn)]
        arena_sizes = []
        for lo, hi in ranges:
            stack, peak = [], 0
            for k in range(lo, hi):
                for a in alloc_order[alloc_ptr[k]: alloc_ptr[k + 1]]:
                    if a < hi:
                        stack.append(int(r_all[a]) ** 2)
                peak = max(peak, sum(stack))
                if lo <= parent[k] < hi:
                    stack.pop()
            arena_sizes.append(peak)
        work = sizes.astype(np.float64) ** 3 / 3 + sizes**2 * r_all + sizes * r_all**2 / 2
        self.n = n
        self.nnz = int(indices.size)
        self.num_supernodes = nsn
        self.flops = float(2 * work.sum())
        self.factor_nnz = int((sizes * (sizes + 1) // 2 + sizes * r_all).sum())
        self.parallel = split is not None
        self._split = split
        self._ranges = ranges
        self._indptr = indptr
        self._orig_off = orig_off.astype(np.int32)  # int32 indices: half the cache footprint
        self._sn = sn
        self._fr_ptr = fr_ptr
        self._fronts = np.concatenate(fronts).astype(np.int32)
        self._parent = parent
        self._alloc_ptr = alloc_ptr
        self._alloc = alloc_order.astype(np.int64)
        self._rel_ptr = rel_ptr
        self._rel = rel.astype(np.int32)
        self._use_blas = work >= blas_min_work
        self._l_ptr = np.zeros(nsn + 1, dtype=np.int64)
        self._l_ptr[1:] = np.cumsum(sizes * m_all)
        self._lstore = np.zeros(int(self._l_ptr[-1]))
        self._arenas = [np.zeros(max(a, 1)) for a in arena_sizes]
        self._slots = [np.zeros(nsn + 1, dtype=np.int64) for _ in ranges]
        self._tmps = [np.zeros(max(int(r_all.max()), 1)) for _ in ranges]
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = 0
        self._factored = False

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_pool"] = None
        return state

    def _in_worker(self, fn, *args):
        # A forked child inherits the executor but not its thread: make a new one there.
        if self._pool is None or self._pool_pid != os.getpid():
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="multifrontal")
            self._pool_pid = os.getpid()
        return self._pool.submit(fn, *args)

    def _factor_range(self, data: np.ndarray, i: int, y: np.ndarray | None = None) -> int:
        lo, hi = self._ranges[i]
        fused = y is not None
        return _factor_range(lo, hi, data, self._indptr, self._orig_off, self._sn, self._fr_ptr, self._parent,
                             self._alloc_ptr, self._alloc, self._rel_ptr, self._rel, self._use_blas, self._l_ptr,
                             self._lstore, self._arenas[i], self._slots[i], fused, y if fused else self._tmps[i],
                             self._fronts, self._tmps[i])

    def _check_values(self, data: np.ndarray) -> np.ndarray:
        data = np.ascontiguousarray(data, dtype=np.float64)
        if data.shape != (self.nnz,):
            raise ValueError(f"MultifrontalCholesky.factor: expected {self.nnz} values, got shape {data.shape}")
        if not np.isfinite(data).all():
            bad = int(np.flatnonzero(~np.isfinite(data))[0])
            raise ValueError(f"MultifrontalCholesky.factor: value {bad} is {data[bad]} (values must be finite)")
        return data

    def _check_rhs(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if b.shape != (self.n,):
            raise ValueError(f"MultifrontalCholesky.solve: expected shape ({self.n},), got {b.shape}")
        return b

    def factor(self, data: np.ndarray) -> None:
        """Numeric factorisation of the matrix with CSC values ``data`` (lower triangle).

        With two independent subtrees under the root (nested dissection), the first is
        factored in a worker thread while the calling thread factors the second; the
        result does not depend on the timing (each subtree is computed alike).

        Raises:
            NotPositiveDefiniteError: a non-positive pivot (names the column).
        """
        self._factor_all(self._check_values(data), None)

    def factor_solve(self, data: np.ndarray, b: np.ndarray) -> np.ndarray:
        """:meth:`factor` then :meth:`solve`, with the forward substitution done inside
        the factorisation (each front's step while its panel is in cache): the same
        result as the two calls, with one pass fewer over the factor."""
        data = self._check_values(data)
        b = self._check_rhs(b)
        y = self._factor_all(data, b)
        self._backward_all(y)
        return y

    def _factor_all(self, data: np.ndarray, b: np.ndarray | None) -> np.ndarray | None:
        """Factor (BLAS held to one thread per caller); with ``b``, return ``L^{-1} b``."""
        self._factored = False
        fused = b is not None
        y = b.copy() if fused else None
        with _BLAS_THREADS.limit(limits=1, user_api="blas"):
            if self._split is None:
                fail = self._factor_range(data, 0, y)
            else:
                y_a = b.copy() if fused else None
                job = self._in_worker(self._factor_range, data, 0, y_a)
                fail_b = self._factor_range(data, 1, y)
                fail = job.result() or fail_b
                if not fail:
                    ca, cb, root = self._split
                    if fused:
                        self._merge_forward(y, y_a, b)
                    tmp = self._tmps[1]
                    fail = _factor_root(root, data, self._indptr, self._orig_off, self._sn, self._fr_ptr,
                                        self._rel_ptr, self._rel, self._l_ptr, self._lstore, self._arenas[0], ca,
                                        self._arenas[1], cb, self._use_blas[root], fused, y if fused else tmp,
                                        self._fronts, tmp)
        if fail:
            raise NotPositiveDefiniteError(f"matrix is not positive definite (pivot of column {fail - 1} <= 0)")
        self._factored = True
        return y

    def _merge_forward(self, y: np.ndarray, y_a: np.ndarray, b: np.ndarray) -> None:
        """Combine the two subtrees' forward sweeps (``y_a`` from the first, ``y`` from the
        second, both started from ``b``): each subtracted its contributions from its own
        copy of the root's rows."""
        _, _, root = self._split
        e_a, e_b = int(self._sn[self._ranges[0][1]]), int(self._sn[root])
        y[:e_a] = y_a[:e_a]
        y[e_b:] += y_a[e_b:] - b[e_b:]

    def _sweep(self, kernel, y: np.ndarray, i: int) -> None:
        lo, hi = self._ranges[i]
        kernel(y, lo, hi, self._sn, self._fr_ptr, self._fronts, self._l_ptr, self._lstore, self._tmps[i])

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^{-1} b`` with the last factorisation (``b`` in elimination order)."""
        if not self._factored:
            raise RuntimeError("MultifrontalCholesky.solve before a successful factor()")
        b = self._check_rhs(b)
        y = b.copy()
        if self._split is None:
            self._sweep(_forward, y, 0)
        else:
            _, _, root = self._split
            y_a = b.copy()
            job = self._in_worker(self._sweep, _forward, y_a, 0)
            self._sweep(_forward, y, 1)
            job.result()
            self._merge_forward(y, y_a, b)
            _forward(y, root, root + 1, self._sn, self._fr_ptr, self._fronts, self._l_ptr, self._lstore, self._tmps[1])
        self._backward_all(y)
        return y

    def _backward_all(self, y: np.ndarray) -> None:
        """``y <- L^{-T} y``: the root, then the two subtrees in two threads."""
        if self._split is None:
            self._sweep(_backward, y, 0)
            return
        _, _, root = self._split
        _backward(y, root, root + 1, self._sn, self._fr_ptr, self._fronts, self._l_ptr, self._lstore, self._tmps[1])
        job = self._in_worker(self._sweep, _backward, y, 0)
        self._sweep(_backward, y, 1)
        job.result()
