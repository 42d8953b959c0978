"""Compiled passes over a task graph's model (numba; plain arrays in, ``cache=True``)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["can_terminate"]


@njit(cache=True)
def can_terminate(indptr, indices, data, n_actions, active, actions, out):  # pragma: no cover - jitted
    """Grow ``out`` (uint64 [S], bit i: subtask i can end from s) to its fixed point; return the sweeps.

    Up to 64 subtasks at once, one bit each. On entry ``out[s]`` holds the bits of the
    subtasks for which ``s`` is terminal; ``active[s]`` (uint64 [S]) those for which it is
    active and ``actions[a]`` (uint64 [A]) those whose primitives include action ``a``.
    Bit i of ``s`` is set once some allowed action has a successor with bit i (``T > 0``
    in the CSR ``indptr/indices/data``, rows ``s * A + a``; unavailable pairs have empty
    rows). Sweeps alternate forward and backward over the states (Gauss-Seidel): on
    grid-like index orders a few sweeps reach the fixed point, each one pass over the
    model for every subtask together, where a search per subtask would make one each.
    """
    n_states = out.shape[0]
    sweeps = 0
    changed = True
    while changed:
        changed = False
        forward = sweeps % 2 == 0
        sweeps += 1
        for i in range(n_states):
            s = i if forward else n_states - 1 - i
            need = active[s] & ~out[s]
            if need == 0:
                continue
            got = np.uint64(0)
            for a in range(n_actions):
                m = need & actions[a]
                if m == 0:
                    continue
                row = s * n_actions + a
                for k in range(indptr[row], indptr[row + 1]):
                    if data[k] > 0.0:
                        got |= out[indices[k]] & m
            if got != 0:
                out[s] |= got
                changed = True
    return sweeps


@njit(cache=True)
def running(indptr, indices, data, n_actions, active, actions, children, out):  # pragma: no cover - jitted
    """Grow ``out`` (uint64 [S], bit i: subtask i may be running in s) to its fixed point.

    On entry ``out`` holds the root's bit on its start states. A subtask running in
    ``s`` may call each child ``j`` active there (``children[i]``, uint64 [n]: the bits
    of i's children), and its primitives (``actions[a]`` as in :func:`can_terminate`) carry
    it to every successor where it is still active. Forward and backward sweeps
    alternate until nothing changes; returns their number.
    """
    n_states = out.shape[0]
    n_sub = children.shape[0]
    one = np.uint64(1)
    sweeps = 0
    changed = True
    while changed:
        changed = False
        forward = sweeps % 2 == 0
        sweeps += 1
        for i in range(n_states):
            s = i if forward else n_states - 1 - i
            r = out[s]
            if r == 0:
                continue
            calls = np.uint64(0)
            for b in range(n_sub):
                if (r >> np.uint64(b)) & one:
                    calls |= children[b]
            new = calls & active[s] & ~r
            if new != 0:
                r |= new
                out[s] = r
                changed = True
            for a in range(n_actions):
                m = r & actions[a]
                if m == 0:
                    continue
                row = s * n_actions + a
                for k in range(indptr[row], indptr[row + 1]):
                    if data[k] > 0.0:
                        j = indices[k]
                        add = m & active[j] & ~out[j]
                        if add != 0:
                            out[j] |= add
                            changed = True
    return sweeps
