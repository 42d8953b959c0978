"""A software prefetch for the Bellman sweeps' gathers on large models.

At a million states a Jacobi sweep is bound by the latency of its random gathers
``v[indices[k]]`` (``v`` is 8 MB, beyond the L2 cache): each one waits on memory.
Prefetching the value ``AHEAD`` entries ahead overlaps those waits. Measured on a
2-core AMD EPYC VM (``benchmarks/sweep_variants.py``, interleaved rounds): at 1e6 states
the sweep runs 1.1-2.5x faster on one thread, and up to 1.4x on two; at 1e4 and 1e5 states,
where ``v`` fits in cache, the extra load and test per entry make it 1.0-1.4x slower. So
the sweeps prefetch from :data:`PREFETCH_MIN_STATES` states on only (a separate compiled
kernel, so small models pay nothing, not even its compile time).
"""

from __future__ import annotations

from typing import Any

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["AHEAD", "PREFETCH_MIN_STATES", "prefetch"]

#: entries ahead of the one being summed whose value is prefetched (16 to 64 measured alike)
AHEAD = 32
#: models with at least this many states sweep with prefetching kernels (``v`` of 2 MB and more)
PREFETCH_MIN_STATES = 262_144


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
