"""Explicit short vectors and unchecked element access for numba kernels.

The multifrontal kernels (:mod:`sono_mj.multifrontal`) spend their time in loops of 5 to
100 elements over columns that all live in one storage array. Written with NumPy
slices, each slice is a new array object (a reference-count increment and decrement,
i.e. two function calls, per slice), each ``a[i]`` handles negative indices, and LLVM
guards every vectorised loop with run-time aliasing checks and a scalar remainder loop
that, at these lengths, does most of the work. The functions here compile to single
instructions instead:

* :data:`vec` is a numba type lowered to LLVM's ``<4 x double>`` (one AVX register);
  :func:`vload`/:func:`vstore` move four consecutive ``float64`` at an element offset of
  a 1-D array, :func:`vbcast` splats a scalar, :func:`vfnma` is ``c - a * b`` (LLVM's
  ``fmuladd``: one FMA instruction where the CPU has it), :func:`vadd`, :func:`vsub`,
  :func:`vmul`, :func:`vabs`, :func:`vmax`, :func:`vmin`, and the reductions of the four
  lanes :func:`vhsum`, :func:`vhmax`, :func:`vhmin`.
* :func:`ld`/:func:`st` read and write one element at an offset.

None of them checks bounds: callers keep every offset inside the array. Tails of fewer
than four elements are done with :func:`ld`/:func:`st`: masked vector stores are
correct but, on the Intel cores measured, a later load that overlaps a masked store
waits for it to retire (a leaf front took 2.7 us with masked tails, 1.3 us with scalar
ones). Four lanes rather than eight: the columns are short, so the tails would grow.

**Checked mode.** With the environment variable ``SONO_MJ_CHECKED=1`` set before this
module is imported, :func:`vload`, :func:`vstore`, :func:`ld` and :func:`st` check that
the elements ``idx .. idx + k - 1`` they touch (``k`` = :data:`LANES` or 1) lie in
``0 .. arr.size - 1`` and raise :class:`IndexError` with ``idx``, ``k`` and the size
instead of reading or writing outside the array; :data:`JIT_OPTIONS`, which every kernel
built on these functions passes to ``numba.njit``, then also turns on numba's own bounds
checks of ``a[i]`` and turns off the on-disk cache (a cached unchecked build would be
loaded otherwise: numba's cache key does not see the variable). Unset (the default), the
functions compile to the bare loads and stores above. ``tests/test_simd.py`` runs the
solver's tests in a subprocess in checked mode.
"""

from __future__ import annotations

import os

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core.errors import TypingError
from numba.extending import intrinsic, models, register_model

__all__ = [
    "CHECKED", "JIT_OPTIONS", "LANES", "vec", "vload", "vstore", "vbcast", "vzero", "vfnma", "vadd", "vsub", "vmul", "vabs", "vmax", "vmin",
    "vhsum", "vhmax", "vhmin", "ld", "st",
]

#: Lanes of :data:`vec`.
LANES = 4
#: Bounds-checked loads and stores (``SONO_MJ_CHECKED`` set to anything but "" or "0").
CHECKED: bool = os.environ.get("SONO_MJ_CHECKED", "0").strip() not in ("", "0")
#: ``numba.njit`` options for kernels built on this module: cached on disk unless checked,
#: numba's own indexing bounds-checked when checked.
JIT_OPTIONS: dict[str, bool] = {"cache": not CHECKED, "boundscheck": CHECKED}
_VT = ir.VectorType(ir.DoubleType(), LANES)
_I32 = ir.IntType(32)


class _VecType(types.Type):
    def __init__(self) -> None:
        super().__init__(name=f"float64x{LANES}")


#: The numba type of a vector of :data:`LANES` float64.
vec = _VecType()


@register_model(_VecType)
class _VecModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, _VT)


def _require_flat(arr, name: str) -> None:
    """Typing-time check: the offsets address a 1-D C-contiguous array (element ``idx`` at
    ``data + idx``), whatever the mode."""
    if not (isinstance(arr, types.Array) and arr.ndim == 1 and arr.layout == "C"):
        raise TypingError(f"sono_mj.simd.{name} needs a 1-D C-contiguous array, got {arr}")


def _element_ptr(context, builder, arrty, arr, idx):
    data = context.make_array(arrty)(context, builder, arr).data
    return builder.gep(data, [idx], inbounds=True)


def _fmuladd(builder, a, b, c):
    fnty = ir.FunctionType(_VT, [_VT, _VT, _VT])
    fn = cgutils.get_or_insert_function(builder.module, fnty, f"llvm.fmuladd.v{LANES}f64")
    return builder.call(fn, [a, b, c])


@intrinsic
def vload(typingctx, arr, idx):
    """``arr[idx : idx + LANES]`` as a vector (no alignment needed)."""
    _require_flat(arr, "vload")

    def codegen(context, builder, sig, args):
        ptr = builder.bitcast(_element_ptr(context, builder, sig.args[0], args[0], args[1]), _VT.as_pointer())
        return builder.load(ptr, align=8)

    return vec(arr, idx), codegen


@intrinsic
def vstore(typingctx, arr, idx, v):
    """``arr[idx : idx + LANES] = v``."""
    _require_flat(arr, "vstore")

    def codegen(context, builder, sig, args):
        ptr = builder.bitcast(_element_ptr(context, builder, sig.args[0], args[0], args[1]), _VT.as_pointer())
        builder.store(args[2], ptr, align=8)
        return context.get_dummy_value()

    return types.none(arr, idx, v), codegen


@intrinsic
def vbcast(typingctx, x):
    """The vector with every lane ``x``."""

    def codegen(context, builder, sig, args):
        x = context.cast(builder, args[0], sig.args[0], types.float64)
        v = builder.insert_element(ir.Constant(_VT, ir.Undefined), x, ir.Constant(_I32, 0))
        return builder.shuffle_vector(v, ir.Constant(_VT, ir.Undefined), ir.Constant(ir.VectorType(_I32, LANES), [0] * LANES))

    return vec(x), codegen


@intrinsic
def vzero(typingctx):
    """The zero vector."""

    def codegen(context, builder, sig, args):
        return ir.Constant(_VT, [0.0] * LANES)

    return vec(), codegen


@intrinsic
def vfnma(typingctx, a, b, c):
    """``c - a * b`` lane by lane (fused where the CPU has FMA)."""

    def codegen(context, builder, sig, args):
        return _fmuladd(builder, builder.fneg(args[0]), args[1], args[2])

    return vec(a, b, c), codegen


@intrinsic
def vadd(typingctx, a, b):
    """``a + b`` lane by lane."""

    def codegen(context, builder, sig, args):
        return builder.fadd(args[0], args[1])

    return vec(a, b), codegen


@intrinsic
def vmul(typingctx, a, b):
    """``a * b`` lane by lane."""

    def codegen(context, builder, sig, args):
        return builder.fmul(args[0], args[1])

    return vec(a, b), codegen


@intrinsic
def vsub(typingctx, a, b):
    """``a - b`` lane by lane."""

    def codegen(context, builder, sig, args):
        return builder.fsub(args[0], args[1])

    return vec(a, b), codegen


def _vector_intrinsic(name):
    def codegen(context, builder, sig, args):
        fnty = ir.FunctionType(_VT, [_VT] * len(args))
        fn = cgutils.get_or_insert_function(builder.module, fnty, f"llvm.{name}.v{LANES}f64")
        return builder.call(fn, list(args))

    return codegen


@intrinsic
def vabs(typingctx, a):
    """``|a|`` lane by lane."""
    return vec(a), _vector_intrinsic("fabs")


@intrinsic
def vmax(typingctx, a, b):
    """The larger of ``a`` and ``b`` lane by lane (finite inputs: no NaN semantics)."""
    return vec(a, b), _vector_intrinsic("maxnum")


@intrinsic
def vmin(typingctx, a, b):
    """The smaller of ``a`` and ``b`` lane by lane (finite inputs: no NaN semantics)."""
    return vec(a, b), _vector_intrinsic("minnum")


def _lane_reduction(combine):
    """Codegen reducing a vector's lanes pairwise, ``combine(builder, x, y)`` per pair."""

    def codegen(context, builder, sig, args):
        lanes = [builder.extract_element(args[0], ir.Constant(_I32, k)) for k in range(LANES)]
        while len(lanes) > 1:
            half = len(lanes) // 2
            lanes = [combine(builder, lanes[k], lanes[k + half]) for k in range(half)]
        return lanes[0]

    return codegen


def _scalar_intrinsic(name):
    def combine(builder, x, y):
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType()] * 2)
        return builder.call(cgutils.get_or_insert_function(builder.module, fnty, f"llvm.{name}.f64"), [x, y])

    return combine


@intrinsic
def vhmax(typingctx, v):
    """The largest lane."""
    return types.float64(v), _lane_reduction(_scalar_intrinsic("maxnum"))


@intrinsic
def vhmin(typingctx, v):
    """The smallest lane."""
    return types.float64(v), _lane_reduction(_scalar_intrinsic("minnum"))


@intrinsic
def vhsum(typingctx, v):
    """The sum of the lanes, ``(v0 + v2) + (v1 + v3)``."""
    return types.float64(v), _lane_reduction(lambda builder, x, y: builder.fadd(x, y))


@intrinsic
def ld(typingctx, arr, idx):
    """``arr[idx]`` for ``0 <= idx < arr.size`` (no negative-index or bounds handling)."""
    _require_flat(arr, "ld")

    def codegen(context, builder, sig, args):
        return builder.load(_element_ptr(context, builder, sig.args[0], args[0], args[1]))

    return arr.dtype(arr, idx), codegen


@intrinsic
def st(typingctx, arr, idx, x):
    """``arr[idx] = x`` for ``0 <= idx < arr.size``."""
    _require_flat(arr, "st")

    def codegen(context, builder, sig, args):
        x = context.cast(builder, args[2], sig.args[2], sig.args[0].dtype)
        builder.store(x, _element_ptr(context, builder, sig.args[0], args[0], args[1]))
        return context.get_dummy_value()

    return types.none(arr, idx, x), codegen


if CHECKED:
    _vload_unchecked, _vstore_unchecked, _ld_unchecked, _st_unchecked = vload, vstore, ld, st

    @njit
    def _out_of_range(idx, k, size):
        """Raise the IndexError (a call of its own: the message is built only here)."""
        raise IndexError("sono_mj.simd (SONO_MJ_CHECKED): elements (first, count) outside the array (size):", idx, k,
                         size)

    @njit(inline="always")
    def _check_range(arr, idx, k):
        """Raise IndexError unless ``arr`` has elements ``idx .. idx + k - 1``."""
        if idx < 0 or idx + k > arr.size:
            _out_of_range(np.int64(idx), np.int64(k), np.int64(arr.size))

    @njit(inline="always")
    def vload(arr, idx):  # noqa: F811 - the checked variant
        """Checked :func:`vload`."""
        _check_range(arr, idx, LANES)
        return _vload_unchecked(arr, idx)

    @njit(inline="always")
    def vstore(arr, idx, v):  # noqa: F811
        """Checked :func:`vstore`."""
        _check_range(arr, idx, LANES)
        _vstore_unchecked(arr, idx, v)

    @njit(inline="always")
    def ld(arr, idx):  # noqa: F811
        """Checked :func:`ld`."""
        _check_range(arr, idx, 1)
        return _ld_unchecked(arr, idx)

    @njit(inline="always")
    def st(arr, idx, x):  # noqa: F811
        """Checked :func:`st`."""
        _check_range(arr, idx, 1)
        _st_unchecked(arr, idx, x)
