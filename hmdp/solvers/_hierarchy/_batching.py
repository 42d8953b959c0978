"""Sibling subtask models solved together as one block-diagonal SMDP.

The 16 Nav bindings of a 50 x 50 Taxi are small models of the same height in the graph:
one Gauss-Seidel solve and one exact evaluation over their block-diagonal union costs less
than 16 solves. The union's structure is kept with the first model's plan while the
models' patterns stay the same; large models are solved one by one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from hmdp._smdp import SMDP
from hmdp.solvers import _hkernels as _hk
from hmdp.solvers._hierarchy._build import _Built
from hmdp.solvers._hierarchy._cache import _Scratch
from hmdp.solvers._hierarchy._evaluation import _solve_model, _Solved

#: sibling subtask SMDPs with more states than this in all are solved one by one, not combined
_COMBINE_STATES = 50_000


@dataclass(frozen=True, eq=False)
class _Batch:
    """Block-diagonal union of sibling SMDPs: every block's active states first, then every exit."""

    smdp: SMDP  # its weights, rewards and terminal values are those of the models combined first
    act: np.ndarray  # [B + 1] offsets of each block's active states
    ex: np.ndarray  # [B + 1] offsets of each block's exits (after all active states)
    n_actions: int
    order: np.ndarray  # Gauss-Seidel order of the batch's active states (its structure only)


def _combine(smdps: Sequence[SMDP], ns: Sequence[int]) -> _Batch:
    """Block-diagonal union of SMDPs whose first ``ns[b]`` states are active (actions padded)."""
    Cm = max(m.n_actions for m in smdps)
    act = np.cumsum([0, *ns]).astype(np.int64)
    ex = np.cumsum([0, *(m.n_states - n for m, n in zip(smdps, ns, strict=True))]).astype(np.int64)
    n_act = int(act[-1])
    N = n_act + int(ex[-1])
    rewards = np.zeros((N, Cm))
    available = np.zeros((N, Cm), dtype=bool)
    terminal = np.zeros(N, dtype=bool)
    tvals = np.zeros(N)
    counts = np.zeros(N * Cm + 1, dtype=np.int64)
    for i, (m, n) in enumerate(zip(smdps, ns, strict=True)):
        C = m.n_actions
        # the block's row lengths at its batch rows: active state s at act[i] + s, exit e at n_act + ex[i] + e
        st = np.arange(m.n_states, dtype=np.int64)
        brow = np.where(st < n, int(act[i]) + st, n_act + int(ex[i]) - n + st)
        counts[(brow[:, None] * Cm + np.arange(C)).ravel() + 1] = np.diff(m._arrays.indptr)
        a0, a1, e0, e1 = int(act[i]), int(act[i + 1]), n_act + int(ex[i]), n_act + int(ex[i + 1])
        rewards[a0:a1, :C] = m.rewards[:n]
        rewards[e0:e1, :C] = m.rewards[n:]
        available[a0:a1, :C] = m.available[:n]
        available[e0:e1, :C] = m.available[n:]
        terminal[a0:a1] = m.terminal[:n]
        terminal[e0:e1] = m.terminal[n:]
        tvals[a0:a1] = m.terminal_values[:n]
        tvals[e0:e1] = m.terminal_values[n:]
    indptr = np.cumsum(counts, out=counts)
    indices = np.empty(int(indptr[-1]), dtype=np.int32)
    weights = np.empty(int(indptr[-1]), dtype=np.float64)
    for i, (m, n) in enumerate(zip(smdps, ns, strict=True)):
        _hk.block_fill(
            m._arrays.indptr,
            m._arrays.indices,
            m._arrays.weights,
            n,
            m.n_states,
            m.n_actions,
            int(act[i]),
            int(ex[i]),
            n_act,
            Cm,
            indptr,
            indices,
            weights,
        )
    smdp = SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
        indptr=indptr,
        indices=indices,
        weights=weights,
        rewards=rewards,
        terminal=terminal,
        terminal_values=tvals,
        available=available,
    )
    order = _hk.bfs_order(indptr, indices, weights, available, n_act, N, Cm)
    return _Batch(smdp=smdp, act=act, ex=ex, n_actions=Cm, order=order)


def _batch_of(built: Sequence[_Built]) -> tuple[_Batch, SMDP]:
    """Return the block-diagonal batch of sibling models and its SMDP with these models' numbers.

    The batch's structure is cached with the first model's plan while the models' patterns
    stay the same. Its entries are the blocks' entries in block order (their exit rows are
    empty), so its weights are the blocks' weights concatenated.
    """
    # the patterns the models were built on (not the plans' current ones: a concurrent solve may
    # have installed others since)
    pats = tuple(b.pattern for b in built)
    plan0 = built[0].plan
    hit = plan0.batch
    if (
        hit is not None
        and len(hit[0]) == len(pats)
        and all(a is b for a, b in zip(hit[0], pats, strict=True))
    ):
        batch = hit[1]
    else:
        batch = _combine([b.smdp for b in built], [b.n for b in built])
        if all(p is not None for p in pats):
            plan0.batch = (pats, batch)
        return batch, batch.smdp
    N, Cm = batch.smdp.n_states, batch.n_actions
    n_act = int(batch.act[-1])
    # in the first model's working arrays when it has them (nothing solved keeps these)
    scr = built[0].scratch if built[0].scratch is not None else _Scratch()
    rewards = scr.get("batch_rewards", (N, Cm))
    rewards[:] = 0.0
    tvals = scr.get("batch_terminal_values", (N,))
    tvals[:] = 0.0
    weights = scr.get("batch_weights", (int(batch.smdp.indices.size),))
    off = 0
    for b in built:
        w = b.smdp.weights
        weights[off : off + w.size] = w
        off += w.size
    for i, b in enumerate(built):
        a0, a1, e0 = int(batch.act[i]), int(batch.act[i + 1]), n_act + int(batch.ex[i])
        m = b.smdp
        rewards[a0:a1, : m.n_actions] = m.rewards[: b.n]
        tvals[e0 : e0 + m.n_states - b.n] = m.terminal_values[b.n :]
    smdp = SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
        indptr=batch.smdp._arrays.indptr,
        indices=batch.smdp._arrays.indices,
        weights=weights,
        rewards=rewards,
        terminal=batch.smdp._arrays.terminal,
        terminal_values=tvals,
        available=batch.smdp._arrays.available,
    )
    return batch, smdp


def _solve_level(built: Sequence[_Built], needs: Sequence[bool], tol: float, max_iter: int) -> list[_Solved]:
    """Greedy-optimal policies of independent subtask models and their exact evaluation.

    Small models (the Nav bindings) share one solve as one block-diagonal SMDP; large ones
    are solved one by one, where copying them into one block-diagonal SMDP would cost more
    than it saves. ``needs[b]``: whether model ``b``'s exit kernel is wanted (a caller reads it).
    """
    if len(built) == 1 or sum(b.smdp.n_states for b in built) > _COMBINE_STATES:
        return [
            _solve_model(b.smdp, b.n, need, tol, max_iter, b.node.task.name, b.zidx, b.top, scratch=b.scratch)
            for b, need in zip(built, needs, strict=True)
        ]
    batch, smdp = _batch_of(built)
    names = ", ".join(b.node.task.name for b in built)
    zidx = np.concatenate([b.zidx + batch.act[i] for i, b in enumerate(built)])
    policy, it, conv, (real, objective, kernel) = _solve_model(
        smdp,
        int(batch.act[-1]),
        any(needs),
        tol,
        max_iter,
        names,
        zidx,
        max(b.top for b in built),
        batch.order,
    )
    out: list[_Solved] = []
    for i, need in enumerate(needs):
        a0, a1, e0, e1 = int(batch.act[i]), int(batch.act[i + 1]), int(batch.ex[i]), int(batch.ex[i + 1])
        k = None
        if kernel is not None and need:
            # block-diagonal: the block's rows are contiguous and lead to the block's exits only
            p0, p1 = int(kernel.indptr[a0]), int(kernel.indptr[a1])
            k = sp.csr_matrix(
                (kernel.data[p0:p1], kernel.indices[p0:p1] - np.int32(e0), kernel.indptr[a0 : a1 + 1] - p0),
                shape=(a1 - a0, e1 - e0),
            )
        out.append((policy[a0:a1], it, conv, (real[a0:a1], objective[a0:a1], k)))
    return out
