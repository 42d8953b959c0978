"""Numba kernels of the hierarchical solver, over the plain CSR arrays of the weight form.

``indptr`` (int64), ``indices`` (int32), ``weights`` (float64) are the CSR arrays of an
SMDP's ``W`` (rows ``s * C + a``). In every subtask model (and every block-diagonal batch
of them) the ``n`` active states come first and the exits after them, so "active" is
``j < n``. Callers validate inputs; the kernels do not check bounds.

Scratch arrays that a kernel reads only where it wrote them first are made with
``np.empty``: on a model of 680,000 states whose interesting part is a few hundred states,
zeroing them would cost more than the work.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from hmdp.solvers._kernels import bfs_levels, falses, minus_ones_i64, zeros_f64, zeros_i64

# ---- building a subtask's model ---------------------------------------------------------------------
# One pass over the model's rows in CSR order (representative i, child column j): each column is a
# primitive action (the flat rows of T) or a child subtask (its exit-kernel row at the child row
# G[i, jm], the exit keys shifted back by the invariant variables); every successor is mapped to a
# model column on the fly (active abstract rows, exits numbered by first appearance and ranked by
# sorted key at the end). Writing row-major in one pass matters: column-by-column passes write at a
# stride of C entries and cost C times the memory traffic.


@njit(cache=True)
def _build_rows(
    reps,
    colkind,
    t_indptr,
    t_indices,
    t_data,
    n_actions,
    prim_act,
    gamma,
    prim_R,
    prim_A,
    G,
    m_values,
    m_voff,
    m_kptr,
    m_kpoff,
    m_kidx,
    m_kdat,
    m_keys,
    m_koff,
    m_group,
    SH,
    exit_mask,
    phi,
    identity,
    lookup,
    inv_radix,
    inv_shape,
    scratch,
    indptr,
    R,
    avail,
):  # pragma: no cover - jitted
    """Build the CSR of a subtask's model over its ``n`` active rows, with ``R`` / ``avail`` (n, C).

    ``colkind[j] >= 0``: column ``j`` is primitive action ``prim_act[colkind[j]]`` (reward and
    availability from ``prim_R`` / ``prim_A`` (n, n_prim)); ``colkind[j] = -1 - jm``: the
    ``jm``-th child subtask, active at child row ``G[i, jm] >= 0``, its values, kernel CSR and
    exit keys concatenated at the offsets ``m_voff``, ``m_kpoff`` (kernel rows), ``m_koff``;
    its exit keys are shifted by ``SH[i, m_group[jm]]`` (the codes of its invariant variables
    at ``reps[i]``; none where ``m_group[jm] < 0``). A successor in ``exit_mask``
    is an exit, keyed by its full index with the subtask's invariant variables zeroed;
    ``scratch`` (int64 over the full states, all -1) numbers the keys.

    Fills ``indptr`` over the ``n * C`` active rows; returns :func:`build_rows`' arrays before
    the sorts: ``indices`` with each exit entry holding its exit's number (in order of first
    appearance), ``keys`` / ``first`` by that number, ``expos`` the exit entries, ``zbuf`` the
    states of ``Z`` unsorted; ``scratch`` still holds the numbers at ``keys``.
    """
    n = reps.shape[0]
    n_cols = colkind.shape[0]
    # sizes first: every buffer is allocated once (growing arrays inside the loop costs reference
    # counting on every access)
    m = 0
    for i in range(n):
        s = reps[i]
        for j in range(n_cols):
            ck = colkind[j]
            if ck >= 0:
                tr = s * n_actions + prim_act[ck]
                m += t_indptr[tr + 1] - t_indptr[tr]
            else:
                jm = -1 - ck
                g = G[i, jm]
                if g >= 0:
                    m += m_kptr[m_kpoff[jm] + g + 1] - m_kptr[m_kpoff[jm] + g]
    indptr[0] = 0
    indices = np.empty(m, dtype=np.int32)
    weights = np.empty(m, dtype=np.float64)
    zmark = falses(n)
    zbuf = np.empty(n, dtype=np.int64)
    nz = 0
    keys = np.empty(m, dtype=np.int64)  # at most one exit per entry; only the first ne are touched
    first = np.empty(m, dtype=np.int64)
    ne = 0
    expos = np.empty(m, dtype=np.int64)
    nex = 0
    ksrc = np.empty(m, dtype=np.int32)
    prim_w = np.empty(m, dtype=np.float64)
    npw = 0
    self_pos = np.empty(m, dtype=np.int64)
    self_row = np.empty(m, dtype=np.int64)
    nself = 0
    top = 0.0
    bad = -1
    p = 0
    for i in range(n):
        s = reps[i]
        for j in range(n_cols):
            ck = colkind[j]
            macro = ck < 0
            shift = 0
            jm = 0
            if not macro:
                avail[i, j] = prim_A[i, ck]
                R[i, j] = prim_R[i, ck]
                tr = s * n_actions + prim_act[ck]
                lo = t_indptr[tr]
                hi = t_indptr[tr + 1]
            else:
                jm = -1 - ck
                g = G[i, jm]
                if g < 0:
                    avail[i, j] = False
                    R[i, j] = 0.0
                    indptr[i * n_cols + j + 1] = p
                    continue
                avail[i, j] = True
                R[i, j] = m_values[m_voff[jm] + g]
                lo = m_kptr[m_kpoff[jm] + g]
                hi = m_kptr[m_kpoff[jm] + g + 1]
                grp = m_group[jm]
                if grp >= 0:
                    shift = SH[i, grp]
            ws = 0.0
            for k in range(lo, hi):
                if macro:
                    sc = m_keys[m_koff[jm] + m_kidx[k]] + shift
                    w = m_kdat[k]
                    ksrc[p] = k
                else:
                    sc = t_indices[k]
                    w = gamma * t_data[k]
                    ksrc[p] = -1 - npw
                    prim_w[npw] = w
                    npw += 1
                if exit_mask[sc]:
                    key = sc
                    for v in range(inv_radix.shape[0]):
                        key -= ((sc // inv_radix[v]) % inv_shape[v]) * inv_radix[v]
                    e = scratch[key]
                    if e < 0:
                        e = ne
                        scratch[key] = e
                        keys[e] = key
                        first[e] = sc
                        ne += 1
                    expos[nex] = p
                    nex += 1
                    indices[p] = e  # the exit's number, ranked below
                else:
                    t = lookup[sc] if identity else lookup[phi[sc]]
                    if t < 0:
                        if bad < 0:
                            bad = p
                        t = 0
                    indices[p] = t
                    if t == i:
                        ws += w
                        self_pos[nself] = p
                        self_row[nself] = i * n_cols + j
                        nself += 1
                    elif not zmark[t]:
                        zmark[t] = True
                        zbuf[nz] = t
                        nz += 1
                weights[p] = w
                p += 1
            indptr[i * n_cols + j + 1] = p
            if ws > top:
                top = ws
    return (
        indices,
        weights,
        keys[:ne],
        first[:ne],
        expos[:nex],
        zbuf[:nz],
        top,
        bad,
        ksrc,
        prim_w[:npw].copy(),
        self_pos[:nself].copy(),
        self_row[:nself].copy(),
    )


def build_rows(*args: Any) -> tuple[Any, ...]:
    """Build the CSR of a subtask's model over its ``n`` active rows (:func:`_build_rows`, then ranked).

    Takes :func:`_build_rows`' arguments; returns ``(indices, weights, exit_keys, exit_full,
    zidx, top, bad, ksrc, prim_w, self_pos, self_row)``: the columns (exits ``n + rank`` of
    their sorted keys) and weights, the sorted keys and one full state of each, the active
    states that are another state's successor (``Z``, sorted), the largest self-loop weight of
    a row, the first entry whose active successor has no row (-1 if none), and for
    :func:`refill` where each weight came from (``ksrc``: the entry of the concatenated
    kernels, or ``-1 - u`` for the ``u``-th primitive entry, weight ``prim_w[u]``) and the
    self-loop entries with their rows. The sorts run in numpy: numba's sort implementations
    cost more to compile (about 3 s on a first run) than they save on these short arrays.
    """
    reps, scratch = args[0], args[27]
    indices, weights, keys, first, expos, zbuf, top, bad, ksrc, prim_w, self_pos, self_row = _build_rows(
        *args
    )
    scratch[keys] = -1  # restore the exit numbering's scratch (all -1 again)
    order = np.argsort(keys, kind="stable")
    rank = np.empty(order.size, dtype=np.int64)
    rank[order] = np.arange(order.size, dtype=np.int64)
    if expos.size:
        indices[expos] = reps.shape[0] + rank[indices[expos]]
    return (
        indices,
        weights,
        keys[order],
        first[order],
        np.sort(zbuf),
        top,
        bad,
        ksrc,
        prim_w,
        self_pos,
        self_row,
    )


@njit(cache=True)
def refill(
    G, colkind, prim_R, prim_A, m_values, m_voff, R, avail, ksrc, m_kdat, prim_w, weights, self_pos, self_row
):  # pragma: no cover - jitted
    """Rewards, availability and weights of a model whose CSR pattern is known.

    (The pattern :func:`build_rows` made from children with the same kernel patterns.)
    ``R[i, j]``, ``avail[i, j]``: ``prim_R`` / ``prim_A``, or the child's value at ``G``
    (available where ``G >= 0``); ``weights[p]``: the children's kernel entry ``ksrc[p] >= 0``
    or the primitive weight ``prim_w[-1 - ksrc[p]]``. Returns the largest self-loop weight of
    a row (the entries ``self_pos`` of rows ``self_row``, grouped by row).
    """
    n = G.shape[0]
    n_cols = colkind.shape[0]
    for i in range(n):
        for j in range(n_cols):
            ck = colkind[j]
            if ck >= 0:
                R[i, j] = prim_R[i, ck]
                avail[i, j] = prim_A[i, ck]
            else:
                g = G[i, -1 - ck]
                if g >= 0:
                    R[i, j] = m_values[m_voff[-1 - ck] + g]
                    avail[i, j] = True
                else:
                    R[i, j] = 0.0
                    avail[i, j] = False
    for p in range(ksrc.shape[0]):
        k = ksrc[p]
        weights[p] = m_kdat[k] if k >= 0 else prim_w[-1 - k]
    top = 0.0
    acc = 0.0
    row = -1
    for u in range(self_pos.shape[0]):
        if self_row[u] != row:
            acc = 0.0
            row = self_row[u]
        acc += weights[self_pos[u]]
        if acc > top:
            top = acc
    return top


# ---- block-diagonal batches of sibling models -------------------------------------------------------


@njit(cache=True)
def block_fill(
    indptr,
    indices,
    weights,
    n,
    n_states,
    n_cols,
    act0,
    ex0,
    n_act,
    n_cols_out,
    out_indptr,
    out_indices,
    out_w,
):  # pragma: no cover - jitted
    """Copy one block's entries to its rows of the batch, columns renumbered (actives, then exits)."""
    for s in range(n_states):
        p = act0 + s if s < n else n_act + ex0 + (s - n)
        for a in range(n_cols):
            dst = out_indptr[p * n_cols_out + a]
            for k in range(indptr[s * n_cols + a], indptr[s * n_cols + a + 1]):
                j = indices[k]
                out_indices[dst] = act0 + j if j < n else n_act + ex0 + (j - n)
                out_w[dst] = weights[k]
                dst += 1


# ---- the optimal policy: value iteration on Z, closed form elsewhere -------------------------------


@njit(cache=True)
def _sort_row(idx, w, lo, hi):  # pragma: no cover - jitted
    """Sort the entries ``[lo, hi)`` by column, in place (insertion sort: rows are short)."""
    for p in range(lo + 1, hi):
        c = idx[p]
        x = w[p]
        q = p - 1
        while q >= lo and idx[q] > c:
            idx[q + 1] = idx[q]
            w[q + 1] = w[q]
            q -= 1
        idx[q + 1] = c
        w[q + 1] = x


@njit("void(int64[::1], int64)", cache=True)
def _sort_head(a, m):  # pragma: no cover - jitted
    """Sort ``a[:m]`` (int64) in place: insertion sort up to 16 entries, heapsort above.

    Hand-written, with its one signature given: numba's ``np.sort`` and the slice assignment
    it needs took seconds to compile on a first run.
    """
    if m <= 16:
        for p in range(1, m):
            x = a[p]
            q = p - 1
            while q >= 0 and a[q] > x:
                a[q + 1] = a[q]
                q -= 1
            a[q + 1] = x
        return
    # heapsort: build a max-heap, then move its top behind the shrinking heap
    start = m // 2
    end = m
    while end > 1:
        if start > 0:
            start -= 1
            root = start
        else:
            end -= 1
            x = a[0]
            a[0] = a[end]
            a[end] = x
            root = 0
        x = a[root]
        while True:
            child = 2 * root + 1
            if child >= end:
                break
            if child + 1 < end and a[child + 1] > a[child]:
                child += 1
            if a[child] <= x:
                break
            a[root] = a[child]
            root = child
        a[root] = x


@njit(cache=True)
def sub_model(indptr, indices, weights, zidx, n, n_states, n_cols):  # pragma: no cover - jitted
    """CSR of the model restricted to ``zidx`` (sorted active states, closed under successors) and the exits.

    Rows: ``zidx`` in order, then the ``n_states - n`` exits (empty rows); columns renumbered
    the same way and sorted within each row.
    """
    nz = zidx.shape[0]
    ne = n_states - n
    pos = np.empty(n, dtype=np.int64)  # read only at successors, which are in zidx
    for i in range(nz):
        pos[zidx[i]] = i
    out_ptr = zeros_i64((nz + ne) * n_cols + 1)
    for i in range(nz):
        s = zidx[i]
        for a in range(n_cols):
            row = s * n_cols + a
            out_ptr[i * n_cols + a + 1] = indptr[row + 1] - indptr[row]
    for r in range(out_ptr.shape[0] - 1):
        out_ptr[r + 1] += out_ptr[r]
    m = out_ptr[-1]
    out_idx = np.empty(m, dtype=np.int32)
    out_w = np.empty(m, dtype=np.float64)
    for i in range(nz):
        s = zidx[i]
        for a in range(n_cols):
            row = s * n_cols + a
            p = out_ptr[i * n_cols + a]
            lo = p
            for k in range(indptr[row], indptr[row + 1]):
                j = indices[k]
                out_idx[p] = pos[j] if j < n else nz + (j - n)
                out_w[p] = weights[k]
                p += 1
            _sort_row(out_idx, out_w, lo, p)
    return out_ptr, out_idx, out_w


@njit(cache=True)
def _greedy(indptr, indices, weights, R, avail, s, n_cols, v):  # pragma: no cover - jitted
    """Greedy action at ``s`` with a self-loop in closed form; returns (action, its self-loop weight).

    ``Q(s, a) = (R(s, a) + sum_{s' != s} W(s, a, s') v(s')) / (1 - W(s, a, s))`` (unavailable
    actions skipped): the fixed point of the self-loop, every other successor's value given.
    Ties go to the first action (``np.argmax``).
    """
    best = -np.inf
    arg = 0
    wsel = 0.0
    row0 = s * n_cols
    hi = indptr[row0]
    for a in range(n_cols):
        lo = hi
        hi = indptr[row0 + a + 1]
        if not avail[s, a]:
            continue
        acc = 0.0
        ws = 0.0
        for k in range(lo, hi):
            j = indices[k]
            if j == s:
                ws += weights[k]
            else:
                acc += weights[k] * v[j]
        q = R[s, a] + acc
        if ws != 0.0:  # (most rows have no self-loop: skip the division)
            q /= 1.0 - ws
        if q > best:
            best = q
            arg = a
            wsel = ws
    return arg, wsel


@njit(cache=True)
def closed_form_policy(indptr, indices, weights, R, avail, n, n_cols, v):  # pragma: no cover - jitted
    """Greedy action (:func:`_greedy`) of every active state from the values ``v`` of its successors."""
    policy = zeros_i64(n)
    for s in range(n):
        policy[s] = _greedy(indptr, indices, weights, R, avail, s, n_cols, v)[0]
    return policy


@njit(cache=True)
def _merge_row(
    s, lo, hi, indices, weights, n, zpos, zk_ptr, zk_idx, zk_val, acc, mark, touched
):  # pragma: no cover
    """Accumulate ``P(s, exits) + sum_{s'} P(s, s') K(s')`` over the entries ``[lo, hi)`` of row ``s``.

    Entries into ``s`` itself are skipped; active successors' kernel rows are ``zk_*`` at
    ``zpos``. Returns the number of distinct exits touched (in ``touched``, values in ``acc``).
    """
    nt = 0
    for k in range(lo, hi):
        j = indices[k]
        w = weights[k]
        if j == s:
            continue
        if j >= n:
            e = j - n
            if mark[e] != s:
                mark[e] = s
                acc[e] = 0.0
                touched[nt] = e
                nt += 1
            acc[e] += w
        else:
            zi = zpos[j]
            for q in range(zk_ptr[zi], zk_ptr[zi + 1]):
                e = zk_idx[q]
                if mark[e] != s:
                    mark[e] = s
                    acc[e] = 0.0
                    touched[nt] = e
                    nt += 1
                acc[e] += w * zk_val[q]
    return nt


@njit(cache=True)
def split_pass(
    indptr,
    indices,
    weights,
    R,
    avail,
    n,
    n_cols,
    v,
    zmark,
    zpos,
    pz,
    real,
    extra,
    zk_ptr,
    zk_idx,
    zk_val,
    tv,
    with_extra,
    need_kernel,
    eps,
):  # pragma: no cover - jitted
    """Greedy policy and its exact evaluation at every state off ``Z``, from ``Z``'s, in one pass.

    Every successor of a state off ``Z`` (self-loops aside) is in ``Z`` or an exit. ``v``
    [n + n_exit]: value iteration's values on ``Z`` and the exits (they choose the action,
    :func:`_greedy`); ``real`` / ``extra`` [n]: the exact values of the policy, preset on ``Z``
    (``zmark``; ``zpos`` its row in ``pz``, the policy on ``Z``, and in the kernel rows
    ``zk_*`` of ``Z``), filled here elsewhere: ``(r + sum P v) / (1 - P(s, s))``. With
    ``need_kernel``, the exit kernel of every state, CSR (indptr, indices, data), in row
    order, entries below ``eps`` dropped. ``with_extra=False``: the exits hold no value and
    ``extra`` is zero on ``Z`` (it is neither read nor written). Returns ``(policy, k_ptr,
    k_idx, k_val)``.
    """
    ne = tv.shape[0]
    policy = np.empty(n, dtype=np.int64)
    pself = np.empty(n if need_kernel else 0, dtype=np.float64)
    bound = 0
    for s in range(n):
        if zmark[s]:
            zi = zpos[s]
            policy[s] = pz[zi]
            bound += zk_ptr[zi + 1] - zk_ptr[zi]
            continue
        a, ws = _greedy(indptr, indices, weights, R, avail, s, n_cols, v)
        policy[s] = a
        if need_kernel:
            pself[s] = ws
        row = s * n_cols + a
        x = R[s, a]
        y = 0.0
        for k in range(indptr[row], indptr[row + 1]):
            j = indices[k]
            w = weights[k]
            if j == s:
                continue
            if j >= n:
                if with_extra:
                    y += w * tv[j - n]
                bound += 1
            else:
                x += w * real[j]
                if with_extra:
                    y += w * extra[j]
                zi = zpos[j]
                bound += zk_ptr[zi + 1] - zk_ptr[zi]
        if ws != 0.0:
            x /= 1.0 - ws
            y /= 1.0 - ws
        real[s] = x
        if with_extra:
            extra[s] = y
    k_ptr = zeros_i64(n + 1 if need_kernel else 1)
    if not need_kernel:
        return policy, k_ptr, np.empty(0, dtype=np.int32), np.empty(0, dtype=np.float64)
    k_idx = np.empty(bound, dtype=np.int32)
    k_val = np.empty(bound, dtype=np.float64)
    acc = zeros_f64(ne)
    mark = minus_ones_i64(ne)
    touched = np.empty(ne, dtype=np.int64)
    used = 0
    for s in range(n):
        if zmark[s]:
            zi = zpos[s]
            for q in range(zk_ptr[zi], zk_ptr[zi + 1]):
                k_idx[used] = zk_idx[q]
                k_val[used] = zk_val[q]
                used += 1
            k_ptr[s + 1] = used
            continue
        row = s * n_cols + policy[s]
        nt = _merge_row(
            s,
            indptr[row],
            indptr[row + 1],
            indices,
            weights,
            n,
            zpos,
            zk_ptr,
            zk_idx,
            zk_val,
            acc,
            mark,
            touched,
        )
        _sort_head(touched, nt)
        d = 1.0 - pself[s]  # (1.0 where no self-loop: the division is exact)
        for u in range(nt):
            e = touched[u]
            val = acc[e] / d
            if abs(val) >= eps:
                k_idx[used] = e
                k_val[used] = val
                used += 1
        k_ptr[s + 1] = used
    return policy, k_ptr, k_idx[:used], k_val[:used]


# ---- exact evaluation of a deterministic policy -----------------------------------------------------


@njit(cache=True)
def policy_rows(indptr, indices, weights, n, n_actions, policy, tv):  # pragma: no cover - jitted
    """Split the rows ``(s, policy[s])``, ``s < n``, of ``W`` by where they lead, in one pass.

    Returns ``(in_indptr, in_cols, in_data, ex_indptr, ex_cols, ex_data, pself, ex_tv, zmark, n_z)``:
    the entries into other active states (columns ``< n``, self-loops left out), into exits
    (columns ``>= n``, shifted by ``-n``), both as CSR over the ``n`` rows; the self-loop
    weight of each row; ``sum_e P(s, e) tv[e]``; and the states some other state's row
    leads to (``Z`` of the policy's chain) and their number.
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
    in_indptr = zeros_i64(n + 1)
    ex_indptr = zeros_i64(n + 1)
    in_cols = np.empty(n_in, dtype=np.int32)
    in_data = np.empty(n_in, dtype=np.float64)
    ex_cols = np.empty(n_ex, dtype=np.int32)
    ex_data = np.empty(n_ex, dtype=np.float64)
    pself = zeros_f64(n)
    ex_tv = zeros_f64(n)
    zmark = falses(n)
    nz = 0
    a = 0
    b = 0
    for s in range(n):
        row = s * n_actions + policy[s]
        for k in range(indptr[row], indptr[row + 1]):
            j = indices[k]
            if j >= n:
                ex_cols[b] = j - n
                ex_data[b] = weights[k]
                ex_tv[s] += weights[k] * tv[j - n]
                b += 1
            elif j == s:
                pself[s] += weights[k]
            else:
                in_cols[a] = j
                in_data[a] = weights[k]
                a += 1
                if not zmark[j]:
                    zmark[j] = True
                    nz += 1
        in_indptr[s + 1] = a
        ex_indptr[s + 1] = b
    return in_indptr, in_cols, in_data, ex_indptr, ex_cols, ex_data, pself, ex_tv, zmark, nz


@njit(cache=True)
def peel(in_indptr, in_cols, inner, everything):  # pragma: no cover - jitted
    """Order the ``inner`` states (closed under the policy's successors) successors first, if acyclic.

    Repeatedly takes a state whose successors (self-loops aside) are all taken (reverse
    Kahn). Returns ``(order, count)``: with ``count == inner.size`` the policy's chain on
    ``inner`` is acyclic and ``order`` evaluates every state after its successors; else
    some states reach a cycle. ``everything``: ``inner`` is ``0 .. n-1``.
    """
    m = inner.shape[0]
    n = in_indptr.shape[0] - 1
    pos = np.empty(n, dtype=np.int64)  # read only at inner states
    if not everything:
        for i in range(m):
            pos[inner[i]] = i
    outdeg = np.empty(m, dtype=np.int64)
    pred_ptr = zeros_i64(m + 1)
    for i in range(m):
        s = inner[i]
        outdeg[i] = in_indptr[s + 1] - in_indptr[s]
        for k in range(in_indptr[s], in_indptr[s + 1]):
            j = in_cols[k]
            pj = j if everything else pos[j]
            pred_ptr[pj + 1] += 1
    for i in range(m):
        pred_ptr[i + 1] += pred_ptr[i]
    pred = np.empty(pred_ptr[m], dtype=np.int64)
    cur = pred_ptr[:m].copy()
    for i in range(m):
        s = inner[i]
        for k in range(in_indptr[s], in_indptr[s + 1]):
            j = in_cols[k]
            pj = j if everything else pos[j]
            pred[cur[pj]] = i
            cur[pj] += 1
    queue = np.empty(m, dtype=np.int64)
    tail = 0
    for i in range(m):
        if outdeg[i] == 0:
            queue[tail] = i
            tail += 1
    head = 0
    while head < tail:
        i = queue[head]
        head += 1
        for k in range(pred_ptr[i], pred_ptr[i + 1]):
            p = pred[k]
            outdeg[p] -= 1
            if outdeg[p] == 0:
                queue[tail] = p
                tail += 1
    order = np.empty(tail, dtype=np.int64)
    for t in range(tail):
        order[t] = inner[queue[t]]
    return order, tail


@njit(cache=True)
def eval_rows(
    order,
    start,
    in_indptr,
    in_cols,
    in_data,
    ex_indptr,
    ex_cols,
    ex_data,
    pself,
    r,
    ex_tv,
    real,
    extra,
    need_kernel,
    k_start,
    k_len,
    k_cols,
    k_vals,
    used,
    n_exits,
    eps,
):  # pragma: no cover - jitted
    """Evaluate the states ``order[start:]``, each after its successors (which are evaluated or preset).

    ``v(s) = (r(s) + sum_{s' != s} P(s, s') v(s')) / (1 - P(s, s))`` for the real value and
    for the exits' share (``ex_tv``); with ``need_kernel`` the exit-kernel row too,
    ``K(s) = (P(s, exits) + sum_{s'} P(s, s') K(s')) / (1 - P(s, s))``, its entries below
    ``eps`` dropped, stored in the buffers ``k_cols`` / ``k_vals`` from ``used`` on (row ``s``
    at ``k_start[s]``, ``k_len[s]`` entries, columns sorted). Returns ``(stop, used)``:
    ``stop < order.size`` when the buffers are full (grow them and call again from ``stop``;
    the buffers are never reallocated here: rebinding arrays in the loop costs reference
    counting on every access).
    """
    acc = zeros_f64(n_exits)
    mark = minus_ones_i64(n_exits)
    touched = np.empty(n_exits, dtype=np.int64)
    cap = k_cols.shape[0]
    for t in range(start, order.shape[0]):
        s = order[t]
        nt = 0
        if need_kernel:
            for k in range(ex_indptr[s], ex_indptr[s + 1]):
                e = ex_cols[k]
                if mark[e] != s:
                    mark[e] = s
                    acc[e] = 0.0
                    touched[nt] = e
                    nt += 1
                acc[e] += ex_data[k]
            for k in range(in_indptr[s], in_indptr[s + 1]):
                j = in_cols[k]
                p = in_data[k]
                for q in range(k_start[j], k_start[j] + k_len[j]):
                    e = k_cols[q]
                    if mark[e] != s:
                        mark[e] = s
                        acc[e] = 0.0
                        touched[nt] = e
                        nt += 1
                    acc[e] += p * k_vals[q]
            if used + nt > cap:
                for u in range(nt):
                    mark[touched[u]] = -1
                return t, used
        d = 1.0 - pself[s]
        x = r[s]
        y = ex_tv[s]
        for k in range(in_indptr[s], in_indptr[s + 1]):
            j = in_cols[k]
            x += in_data[k] * real[j]
            y += in_data[k] * extra[j]
        real[s] = x / d
        extra[s] = y / d
        if not need_kernel:
            continue
        _sort_head(touched, nt)
        k_start[s] = used
        cnt = 0
        for u in range(nt):
            e = touched[u]
            val = acc[e] / d
            if abs(val) >= eps:
                k_cols[used + cnt] = e
                k_vals[used + cnt] = val
                cnt += 1
        k_len[s] = cnt
        used += cnt
    return order.shape[0], used


@njit(cache=True)
def compact_rows(k_start, k_len, k_cols, k_vals):  # pragma: no cover - jitted
    """CSR arrays (indptr int64, indices int32, data) of the rows stored at ``k_start`` / ``k_len``."""
    n = k_start.shape[0]
    indptr = zeros_i64(n + 1)
    for s in range(n):
        indptr[s + 1] = indptr[s] + k_len[s]
    indices = np.empty(indptr[n], dtype=np.int32)
    data = np.empty(indptr[n], dtype=np.float64)
    for s in range(n):
        p = indptr[s]
        for q in range(k_start[s], k_start[s] + k_len[s]):
            indices[p] = k_cols[q]
            data[p] = k_vals[q]
            p += 1
    return indptr, indices, data


@njit(cache=True)
def z_system(in_indptr, in_cols, in_data, pself, zidx, everything):  # pragma: no cover - jitted
    """CSR of ``diag(1 - pself[Z]) - P[Z, Z]`` (``Z = zidx``, closed under the policy's successors)."""
    m = zidx.shape[0]
    n = in_indptr.shape[0] - 1
    pos = np.empty(n, dtype=np.int64)  # read only at Z states
    if not everything:
        for i in range(m):
            pos[zidx[i]] = i
    indptr = zeros_i64(m + 1)
    for i in range(m):
        s = zidx[i]
        indptr[i + 1] = indptr[i] + 1 + in_indptr[s + 1] - in_indptr[s]
    indices = np.empty(indptr[m], dtype=np.int32)
    data = np.empty(indptr[m], dtype=np.float64)
    for i in range(m):
        s = zidx[i]
        p = indptr[i]
        indices[p] = i
        data[p] = 1.0 - pself[s]
        p += 1
        for k in range(in_indptr[s], in_indptr[s + 1]):
            j = in_cols[k]
            indices[p] = j if everything else pos[j]
            data[p] = -in_data[k]
            p += 1
    return indptr, indices, data


@njit(cache=True)
def gather_rows(ex_indptr, ex_cols, ex_data, zidx):  # pragma: no cover - jitted
    """CSR of the rows ``zidx`` of the policy's exit entries."""
    m = zidx.shape[0]
    indptr = zeros_i64(m + 1)
    for i in range(m):
        s = zidx[i]
        indptr[i + 1] = indptr[i] + ex_indptr[s + 1] - ex_indptr[s]
    indices = np.empty(indptr[m], dtype=np.int32)
    data = np.empty(indptr[m], dtype=np.float64)
    for i in range(m):
        s = zidx[i]
        p = indptr[i]
        for k in range(ex_indptr[s], ex_indptr[s + 1]):
            indices[p] = ex_cols[k]
            data[p] = ex_data[k]
            p += 1
    return indptr, indices, data


# ---- the solution's tables ----------------------------------------------------------------------------


@njit(cache=True)
def q_table(indptr, indices, weights, R, avail, n, n_cols, v):  # pragma: no cover - jitted
    """Return ``q = R + W v`` and ``c = q - R`` on the active rows (n, n_cols), ``-inf`` where unavailable."""
    q = np.empty((n, n_cols))
    c = np.empty((n, n_cols))
    for s in range(n):
        for a in range(n_cols):
            if not avail[s, a]:
                q[s, a] = -np.inf
                c[s, a] = -np.inf
                continue
            row = s * n_cols + a
            acc = 0.0
            for k in range(indptr[row], indptr[row + 1]):
                acc += weights[k] * v[indices[k]]
            x = R[s, a] + acc
            q[s, a] = x
            c[s, a] = x - R[s, a]
    return q, c


# ---- Gauss-Seidel value iteration on a subtask model ------------------------------------------------


@njit(cache=True)
def bfs_order(indptr, indices, weights, avail, n, n_states, n_cols):  # pragma: no cover - jitted
    """Active states by breadth-first distance to the exits (reversed available entries of positive weight).

    Index order within a distance; states that cannot reach an exit last (the order of
    ``hmdp.solvers``' Gauss-Seidel, exits left out).
    """
    pred_ptr = zeros_i64(n_states + 1)
    for s in range(n):
        for a in range(n_cols):
            if not avail[s, a]:
                continue
            row = s * n_cols + a
            for k in range(indptr[row], indptr[row + 1]):
                if weights[k] > 0.0:
                    pred_ptr[indices[k] + 1] += 1
    for j in range(n_states):
        pred_ptr[j + 1] += pred_ptr[j]
    pred = np.empty(pred_ptr[n_states], dtype=np.int64)
    cur = np.empty(n_states, dtype=np.int64)  # pred_ptr[:n_states] (no slice copy: one overload fewer)
    for _i in range(n_states):
        cur[_i] = pred_ptr[_i]
    for s in range(n):
        for a in range(n_cols):
            if not avail[s, a]:
                continue
            row = s * n_cols + a
            for k in range(indptr[row], indptr[row + 1]):
                if weights[k] > 0.0:
                    j = indices[k]
                    pred[cur[j]] = s
                    cur[j] += 1
    seeds = np.empty(n_states - n, dtype=np.int64)  # the exits (not np.arange: one overload fewer)
    for _i in range(n_states - n):
        seeds[_i] = n + _i
    dist = bfs_levels(pred_ptr, pred, seeds, n_states)  # from the exits, backwards
    # stable counting sort of the active states by distance
    top = n_states + 2
    count = zeros_i64(top + 1)
    for s in range(n):
        count[dist[s] + 1] += 1
    for d in range(top):
        count[d + 1] += count[d]
    order = np.empty(n, dtype=np.int64)
    for s in range(n):
        d = dist[s]
        order[count[d]] = s
        count[d] += 1
    return order


@njit(cache=True)
def discount_bounds(indptr, indices, weights, R, avail, n, n_cols):  # pragma: no cover - jitted
    """Return ``(rho, r_min, stuck)`` of a model's available rows.

    ``rho``: the largest weight a row keeps among the active states; ``r_min``: the smallest
    reward (0 if all are larger); ``stuck``: the first active state with no available action
    (-1 if none).
    """
    rho = 0.0
    r_min = 0.0
    stuck = -1
    for s in range(n):
        any_avail = False
        for a in range(n_cols):
            if not avail[s, a]:
                continue
            any_avail = True
            if R[s, a] < r_min:
                r_min = R[s, a]
            row = s * n_cols + a
            live = 0.0
            for k in range(indptr[row], indptr[row + 1]):
                if indices[k] < n:
                    live += weights[k]
            if live > rho:
                rho = live
        if not any_avail and stuck < 0:
            stuck = s
    return rho, r_min, stuck


@njit(cache=True)
def gs_solve(
    indptr, indices, weights, R, avail, n, n_cols, order, v, coef, tol, max_iter
):  # pragma: no cover - jitted
    """Gauss-Seidel sweeps in place over ``order`` until ``coef * max|change| <= tol``; the greedy policy.

    ``v``: start values (the exits hold their fixed values). The bound is the sup-norm
    contraction bound of :func:`hmdp.solvers.value_iteration` (``coef = rho / (1 - rho)``),
    each row summed reward first, in CSR order, like its sweeps. Returns ``(sweeps,
    residual, converged, policy)``: ``policy`` [n] the first action maximising
    ``R(s, a) + sum W(s, a, .) v`` at each of the ``n`` active states, from the final values.
    """
    it = 0
    res = np.inf
    converged = False
    while it < max_iter:
        it += 1
        res = 0.0
        for t in range(order.shape[0]):
            s = order[t]
            best, _ = _best_action(indptr, indices, weights, R, avail, s, n_cols, v)
            d = abs(best - v[s])
            if d > res:
                res = d
            v[s] = best
        if coef * res <= tol:
            converged = True
            break
    policy = zeros_i64(n)
    for s in range(n):
        policy[s] = _best_action(indptr, indices, weights, R, avail, s, n_cols, v)[1]
    return it, res, converged, policy


@njit(cache=True)
def _best_action(indptr, indices, weights, R, avail, s, n_cols, v):  # pragma: no cover - jitted
    """``(max_a Q, first argmax)`` of ``Q(s, a) = R(s, a) + sum W(s, a, .) v`` over available ``a``."""
    best = -np.inf
    arg = 0
    for a in range(n_cols):
        if not avail[s, a]:
            continue
        row = s * n_cols + a
        acc = R[s, a]
        for k in range(indptr[row], indptr[row + 1]):
            acc += weights[k] * v[indices[k]]
        if acc > best:
            best = acc
            arg = a
    return best, arg


@njit(cache=True)
def components(in_indptr, in_cols, zidx, everything):  # pragma: no cover - jitted
    """Weakly connected components of the policy's chain on ``zidx`` (closed under its successors).

    Returns ``(label, n_components)``, ``label`` [len(zidx)] numbered by first appearance.
    ``everything``: ``zidx`` is ``0 .. n-1``.
    """
    m = zidx.shape[0]
    n = in_indptr.shape[0] - 1
    pos = np.empty(n, dtype=np.int64)  # read only at Z states
    if not everything:
        for i in range(m):
            pos[zidx[i]] = i
    parent = np.empty(m, dtype=np.int64)
    for _i in range(m):  # not np.arange: one overload fewer to compile
        parent[_i] = _i
    for i in range(m):
        s = zidx[i]
        for k in range(in_indptr[s], in_indptr[s + 1]):
            j = in_cols[k]
            a = i
            b = j if everything else pos[j]
            while parent[a] != a:  # find, halving the path
                parent[a] = parent[parent[a]]
                a = parent[a]
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a != b:
                if a < b:
                    parent[b] = a
                else:
                    parent[a] = b
    label = np.empty(m, dtype=np.int64)
    ids = minus_ones_i64(m)
    nc = 0
    for i in range(m):
        a = i
        while parent[a] != a:
            a = parent[a]
        if ids[a] < 0:
            ids[a] = nc
            nc += 1
        label[i] = ids[a]
    return label, nc
