"""A software prefetch for the Bellman sweeps' gathers on large scattered models.

On a large model whose successors lie far from their states (a random model of a
million states) a Jacobi sweep is bound by the latency of its random gathers
``v[indices[k]]``: ``v`` (8 MB) is beyond the L2 cache and each gather waits on memory.
Prefetching the value ``AHEAD`` entries ahead overlaps those waits. Measured on a 2-core
AMD EPYC VM in interleaved rounds (``benchmarks/sweep_variants.py``): at 1e6 random states
1.2-1.8x faster on one thread and 1.1-1.7x on two. Where the gathers hit the cache the
extra load and test per entry only cost: 1.3-1.7x slower at 1e4 random states, level at 1e5,
and 1.4-1.5x slower on Taxi 50x50 with 16 terminals (680,000 states whose successors lie a few
hundred states away). So the sweeps prefetch only on models that :func:`scattered` finds
large and scattered (a separate compiled kernel: other models pay nothing, not even its
compile time).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["AHEAD", "FAR_JUMP", "FAR_SHARE", "PREFETCH_MIN_STATES", "prefetch", "scattered"]

#: entries ahead of the one being summed whose value is prefetched (16 to 64 measured alike)
AHEAD = 32
#: only models with at least this many states can sweep with prefetching kernels (``v`` of 2 MB)
PREFETCH_MIN_STATES = 262_144
#: an entry is far when its successor is this many states (256 KB of values) or more from its state
FAR_JUMP = 32_768
#: a model is scattered when at least this share of its sampled entries is far
FAR_SHARE = 0.25
#: entries sampled (evenly spaced) to decide
_SAMPLE = 4096


def scattered(indptr: np.ndarray, indices: np.ndarray, n_actions: int) -> bool:
    """Whether Bellman sweeps of this model should prefetch (the model is large and scattered).

    Parameters
    ----------
    indptr : np.ndarray
        [S * A + 1] int64, row ``s * A + a`` holds the entries of pair ``(s, a)``.
    indices : np.ndarray
        [nnz] successor states.
    n_actions : int

    Returns
    -------
    bool
        True when ``S >= PREFETCH_MIN_STATES`` and at least ``FAR_SHARE`` of 4,096 evenly
        spaced entries lead ``FAR_JUMP`` states or more away from their own state.
    """
    n_states = (indptr.size - 1) // max(n_actions, 1)
    if n_states < PREFETCH_MIN_STATES or indices.size == 0:
        return False
    k = np.linspace(0, indices.size - 1, _SAMPLE).astype(np.int64)
    states = (np.searchsorted(indptr, k, side="right") - 1) // n_actions
    jump = np.abs(indices[k].astype(np.int64) - states)
    return bool(np.count_nonzero(jump >= FAR_JUMP) >= FAR_SHARE * k.size)


def _prefetch(typingctx: Any, arr: Any, idx: Any) -> Any:
    """``llvm.prefetch`` (read, keep in cache) of the address of ``arr[idx]``; no load, no fault.

    ``idx`` must be a non-negative integer; it is not bounds-checked (a prefetch of any
    address is harmless, but the caller reads ``idx`` from its own in-range arrays).
    """
    sig = types.void(arr, idx)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(
            context, builder, aryty, ary, [args[1]], wraparound=False, boundscheck=False
        )
        i8p = ir.PointerType(ir.IntType(8))
        i32 = ir.IntType(32)
        # declare_intrinsic mangles the name for this llvmlite (typed or opaque pointers)
        fn = builder.module.declare_intrinsic(
            "llvm.prefetch", [i8p], ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        )
        # rw = 0 (read), locality = 3 (keep), cache type = 1 (data)
        builder.call(
            fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)]
        )
        return context.get_dummy_value()

    return sig, codegen


#: ``prefetch(arr, idx)`` inside a jitted function (typed ``Any``: the call drops ``typingctx``)
prefetch: Any = intrinsic(_prefetch)
