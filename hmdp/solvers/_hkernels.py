"""Numba kernels of the hierarchical solver, over the plain CSR arrays of the weight form.

``indptr`` (int64), ``indices`` (int32), ``weights`` (float64) are the CSR arrays of an
SMDP's ``W`` (rows ``s * C + a``). Callers validate inputs; the kernels do not check bounds.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def policy_rows(indptr, indices, weights, n, n_actions, policy):  # pragma: no cover - jitted
    """Split the rows ``(s, policy[s])``, ``s < n``, of ``W`` by where they lead, in one pass.

    Returns ``(in_indptr, in_cols, in_data, ex_indptr, ex_cols, ex_data, pself)``: the
    entries into other active states (columns ``< n``, self-loops left out), into exits
    (columns ``>= n``, shifted by ``-n``), both as CSR over the ``n`` rows, and the
    self-loop weight of each row.
    """
    n_in = 0
    n_ex = 0
    for s in range(n):
        row = s * n_actions + policy[s]
        for k in range(indptr[row], indptr[row + 1]):
            j = indices[k]
            if j >= n:
                n_ex += 1
            elif j != s:
                n_in += 1
    in_indptr = np.zeros(n + 1, dtype=np.int64)
    ex_indptr = np.zeros(n + 1, dtype=np.int64)
    in_cols = np.empty(n_in, dtype=np.int32)
    in_data = np.empty(n_in, dtype=np.float64)
    ex_cols = np.empty(n_ex, dtype=np.int32)
    ex_data = np.empty(n_ex, dtype=np.float64)
    pself = np.zeros(n, dtype=np.float64)
    a = 0
    b = 0
    for s in range(n):
        row = s * n_actions + policy[s]
        for k in range(indptr[row], indptr[row + 1]):
            j = indices[k]
            if j >= n:
                ex_cols[b] = j - n
                ex_data[b] = weights[k]
                b += 1
            elif j == s:
                pself[s] += weights[k]
            else:
                in_cols[a] = j
                in_data[a] = weights[k]
                a += 1
        in_indptr[s + 1] = a
        ex_indptr[s + 1] = b
    return in_indptr, in_cols, in_data, ex_indptr, ex_cols, ex_data, pself


@njit(cache=True)
def primitive_entries(t_indptr, t_indices, t_data, n_actions, a, gamma, reps):  # pragma: no cover - jitted
    """Entries of the rows ``(reps[i], a)`` of a flat model's ``T``: (row i, successor, gamma * p)."""
    m = 0
    for i in range(reps.shape[0]):
        row = reps[i] * n_actions + a
        m += t_indptr[row + 1] - t_indptr[row]
    src = np.empty(m, dtype=np.int64)
    succ = np.empty(m, dtype=np.int64)
    w = np.empty(m, dtype=np.float64)
    b = 0
    for i in range(reps.shape[0]):
        row = reps[i] * n_actions + a
        for k in range(t_indptr[row], t_indptr[row + 1]):
            src[b] = i
            succ[b] = t_indices[k]
            w[b] = gamma * t_data[k]
            b += 1
    return src, succ, w


@njit(cache=True)
def macro_entries(
    reps,
    phi,
    terminal,
    lookup,
    values,
    k_indptr,
    k_indices,
    k_data,
    exit_keys,
    inv_radix,
    inv_shape,
    j,
    R,
    avail,
):  # pragma: no cover - jitted
    """Macro column ``j`` of a subtask's model, read at its representatives, in one pass.

    For every representative ``reps[i]`` where the child is active (``~terminal``): its
    child row ``g = lookup[phi[reps[i]]]``; sets ``R[i, j] = values[g]`` and
    ``avail[i, j]``, and emits the child's exit-kernel row ``g`` as entries (row i, full
    exit state, weight), the exit keys shifted by the invariant variables' codes of
    ``reps[i]`` (mixed radix ``inv_radix`` / ``inv_shape``). Returns ``(src, succ, w, bad)``
    with ``bad`` the first representative without a child row (-1 if none).
    """
    n = reps.shape[0]
    m = 0
    bad = -1
    for i in range(n):
        s = reps[i]
        if terminal[s]:
            continue
        g = lookup[phi[s]]
        if g < 0:
            if bad < 0:
                bad = i
            continue
        m += k_indptr[g + 1] - k_indptr[g]
    src = np.empty(m, dtype=np.int64)
    succ = np.empty(m, dtype=np.int64)
    w = np.empty(m, dtype=np.float64)
    b = 0
    for i in range(n):
        s = reps[i]
        if terminal[s]:
            continue
        g = lookup[phi[s]]
        if g < 0:
            continue
        avail[i, j] = True
        R[i, j] = values[g]
        shift = 0
        for v in range(inv_radix.shape[0]):
            shift += ((s // inv_radix[v]) % inv_shape[v]) * inv_radix[v]
        for k in range(k_indptr[g], k_indptr[g + 1]):
            src[b] = i
            succ[b] = exit_keys[k_indices[k]] + shift
            w[b] = k_data[k]
            b += 1
    return src, succ, w, bad


@njit(cache=True)
def rows_to_csr(row_id, cols, data, n_rows):  # pragma: no cover - jitted
    """CSR arrays (indptr int64, indices int32, data) of entries given by row, keeping their order per row."""
    indptr = np.zeros(n_rows + 1, dtype=np.int64)
    for k in range(row_id.shape[0]):
        indptr[row_id[k] + 1] += 1
    for r in range(n_rows):
        indptr[r + 1] += indptr[r]
    cursor = indptr[:-1].copy()
    indices = np.empty(row_id.shape[0], dtype=np.int32)
    out = np.empty(row_id.shape[0], dtype=np.float64)
    for k in range(row_id.shape[0]):
        r = row_id[k]
        p = cursor[r]
        indices[p] = cols[k]
        out[p] = data[k]
        cursor[r] = p + 1
    return indptr, indices, out
