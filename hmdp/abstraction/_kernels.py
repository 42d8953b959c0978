"""Numba kernels of the abstraction checks, over the plain CSR arrays of a flat model.

``indptr`` (int32 or int64), ``indices`` (int32), ``data`` (float64) are the CSR arrays
of ``T`` (rows ``s * A + a``); ``radix`` / ``shape`` (int64) describe the mixed-radix
state index. Callers validate inputs; the kernels do not check bounds.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def reachable(indptr, indices, n_actions, start, out):  # pragma: no cover - jitted
    """Mark in ``out`` (bool [S]) every state reachable from ``start`` (int64 [m]) along T > 0."""
    n_states = out.shape[0]
    stack = np.empty(n_states, dtype=np.int64)
    top = 0
    for i in range(start.shape[0]):
        s = start[i]
        if not out[s]:
            out[s] = True
            stack[top] = s
            top += 1
    while top > 0:
        top -= 1
        s = stack[top]
        for a in range(n_actions):
            row = s * n_actions + a
            for k in range(indptr[row], indptr[row + 1]):
                j = indices[k]
                if not out[j]:
                    out[j] = True
                    stack[top] = j
                    top += 1


@njit(cache=True)
def changed_variables(indptr, indices, n_actions, a, states, codes, radix, shape, out):  # pragma: no cover
    """``out[i]`` (int64 bit mask): the variables that action ``a`` can change from ``states[i]``.

    ``codes`` (int32 [S, k]) holds every state's value codes; with no rows (int32 [0, k])
    the codes are computed from the mixed radix ``radix`` / ``shape`` (int64 [k]) instead
    (no code table). One kernel for both: one compile on a first run.
    """
    nv = radix.shape[0]
    table = codes.shape[0] > 0
    for i in range(states.shape[0]):
        s = states[i]
        row = s * n_actions + a
        mask = 0
        for k in range(indptr[row], indptr[row + 1]):
            j = indices[k]
            for v in range(nv):
                if table:
                    if codes[s, v] != codes[j, v]:
                        mask |= 1 << v
                elif (s // radix[v]) % shape[v] != (j // radix[v]) % shape[v]:
                    mask |= 1 << v
        out[i] = mask


@njit(cache=True)
def row_mismatch(
    indptr, indices, data, rewards, available, n_actions, a, states, reps, codes, kept, r_tol, p_tol, out
):  # pragma: no cover - jitted
    """``out[i]``: row ``(states[i], a)`` differs from ``(reps[i], a)``.

    Rows agree when availability and reward agree (to ``r_tol``) and their successors
    pair up (both rows are sorted by successor) with equal probabilities (to ``p_tol``),
    equal codes of the kept variables (``kept[v]``) and equal changes of the others.
    ``codes`` (int32 [S, k]) holds every state's value codes.
    """
    nv = codes.shape[1]
    for i in range(states.shape[0]):
        s = states[i]
        r = reps[i]
        bad = available[s, a] != available[r, a] or abs(rewards[s, a] - rewards[r, a]) > r_tol
        rs = s * n_actions + a
        rr = r * n_actions + a
        n = indptr[rs + 1] - indptr[rs]
        if not bad and n != indptr[rr + 1] - indptr[rr]:
            bad = True
        if not bad:
            for k in range(n):
                ks = indptr[rs] + k
                kr = indptr[rr] + k
                if abs(data[ks] - data[kr]) > p_tol:
                    bad = True
                    break
                s2 = indices[ks]
                r2 = indices[kr]
                for v in range(nv):
                    if kept[v]:
                        if codes[s2, v] != codes[r2, v]:
                            bad = True
                    elif codes[s2, v] - codes[s, v] != codes[r2, v] - codes[r, v]:
                        bad = True
                if bad:
                    break
        out[i] = bad
