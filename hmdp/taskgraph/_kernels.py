"""Compiled passes over a task graph's model (numba; plain arrays in, ``cache=True``)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["termination_bits"]


@njit(cache=True)
def termination_bits(
    indptr, indices, data, n_actions, active, actions, children, run, ok
):  # pragma: no cover
    """Grow ``run`` and ``ok`` (uint64 [S], one bit per subtask) to their fixed points; return the sweeps.

    Up to 64 subtasks at once, one bit each. ``active[s]`` (uint64 [S]) holds the bits of
    the subtasks active in ``s``, ``actions[a]`` (uint64 [A]) those whose primitives
    include action ``a`` and ``children[i]`` (uint64 [n]) the bits of i's children.
    Successors are the entries with ``T > 0`` in the CSR ``indptr/indices/data`` (rows
    ``s * A + a``; unavailable pairs have empty rows). Both passes sweep forward and
    backward over the states in turn (Gauss-Seidel): on grid-like index orders a few sweeps
    reach the fixed point, each one pass over the model for every subtask together.

    ``run`` (bit i: subtask i may be running in s): on entry the root's bit on its start
    states. A subtask running in ``s`` may call each child active there, and its
    primitives carry it to every successor where it is still active.

    ``ok`` (bit i: subtask i can end from s): on entry the bits of the subtasks for which
    ``s`` is terminal. Bit i of ``s`` is set once some action of subtask i has a successor
    with bit i.

    Returns ``(sweeps of run, sweeps of ok)``. (One kernel for both passes: one compile
    on a first run.)
    """
    n_states = run.shape[0]
    n_sub = children.shape[0]
    one = np.uint64(1)
    run_sweeps = 0
    changed = True
    while changed:
        changed = False
        forward = run_sweeps % 2 == 0
        run_sweeps += 1
        for i in range(n_states):
            s = i if forward else n_states - 1 - i
            r = run[s]
            if r == 0:
                continue
            calls = np.uint64(0)
            for b in range(n_sub):
                if (r >> np.uint64(b)) & one:
                    calls |= children[b]
            new = calls & active[s] & ~r
            if new != 0:
                r |= new
                run[s] = r
                changed = True
            for a in range(n_actions):
                m = r & actions[a]
                if m == 0:
                    continue
                row = s * n_actions + a
                for k in range(indptr[row], indptr[row + 1]):
                    if data[k] > 0.0:
                        j = indices[k]
                        add = m & active[j] & ~run[j]
                        if add != 0:
                            run[j] |= add
                            changed = True
    ok_sweeps = 0
    changed = True
    while changed:
        changed = False
        forward = ok_sweeps % 2 == 0
        ok_sweeps += 1
        for i in range(n_states):
            s = i if forward else n_states - 1 - i
            need = active[s] & ~ok[s]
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
                        got |= ok[indices[k]] & m
            if got != 0:
                ok[s] |= got
                changed = True
    return run_sweeps, ok_sweeps
