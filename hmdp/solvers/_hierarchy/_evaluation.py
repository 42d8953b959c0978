"""Solving one subtask model: Gauss-Seidel value iteration, the closed-form split, exact evaluation.

Value iteration runs on ``Z``, the states that are another state's successor; every other
state's action, value and exit-kernel row follow from ``Z`` in closed form, in one pass
(:func:`_solve_model`). The greedy policy is evaluated exactly (:func:`_evaluate`): one pass
successors first where its chain is acyclic, else sparse LU per group of connected
components (:func:`_lu_on_z`). See the package docstring of :mod:`hmdp.solvers._hierarchy`.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from hmdp._errors import ModelError
from hmdp._smdp import SMDP
from hmdp.solvers import _hkernels as _hk
from hmdp.solvers._common import UNDISCOUNTED, not_converged
from hmdp.solvers._flat import value_iteration
from hmdp.solvers._hierarchy._cache import _Scratch

#: subtask SMDPs with fewer states are swept on one thread
_PARALLEL_STATES = 200_000


#: models with more active states than this solve value iteration on Z only (_solve_model)
_SPLIT_STATES = 256


#: subtask SMDPs are solved by Gauss-Seidel sweeps, visiting states by distance to the exits: a
#: navigation subtask (a shortest path to its exit) converges in a few sweeps instead of its diameter
_VI_METHOD = "gauss-seidel"


#: kernel entries below this are dropped (weights are at most 1)
_KERNEL_EPS = 1e-15


#: exact evaluations by LU factor the policy's chain by groups of connected components of this many states
_LU_GROUP = 2048


#: a solved model: (policy [n], sweeps, converged, (real values [n], objective [n], exit kernel or None))
_Solved = tuple[np.ndarray, int, bool, tuple[np.ndarray, np.ndarray, sp.csr_matrix | None]]


def _threads(n_states: int) -> int | None:
    """One numba thread for small SMDPs (thread start-up and contention outweigh the work), else all."""
    return 1 if n_states < _PARALLEL_STATES else None


def _solve_model(
    smdp: SMDP,
    n: int,
    need_kernel: bool,
    tol: float,
    max_iter: int,
    name: str,
    zidx: np.ndarray,
    top: float,
    order: np.ndarray | None = None,
    scratch: _Scratch | None = None,
) -> _Solved:
    """Greedy-optimal policy of a model whose first ``n`` states are the active ones, evaluated exactly.

    Value iteration runs on ``Z``, the states that are successors of *other* states (plus
    the exits); every other state's action, value and exit-kernel row follow in closed form
    from them, in one pass (the package docstring). Without such a split (``Z`` is most states),
    value iteration on the whole model, then :func:`_evaluate`. ``zidx`` / ``top``: ``Z``
    and the largest self-loop weight (found by the build); ``order``: the Gauss-Seidel order
    (:func:`_hk.bfs_order`) when known; ``scratch``: working arrays to use (else new ones).
    """
    N, C = smdp.n_states, smdp.n_actions
    use_split = n > _SPLIT_STATES and zidx.size < 0.5 * n and top < 1.0 - 1e-12
    if not use_split:
        policy, _, iterations, converged = _gauss_seidel(smdp, n, tol, max_iter, order)
        real, extra, kernel = _evaluate(smdp, n, C, policy, need_kernel, name)
        return policy, iterations, converged, (real, real + extra, kernel)
    m = int(zidx.size)
    ne = N - n
    scr = _Scratch() if scratch is None else scratch
    real = np.empty(n)  # written at Z here, elsewhere by the pass
    extra = scr.get("extra", (n,))
    zmark = scr.get("zmark", (n,), np.bool_)
    zmark[:] = False
    zpos = scr.get("zpos", (n,), np.int32 if n < 2**31 else np.int64)  # read at Z only
    iterations, converged = 0, True
    if m:
        ids = np.concatenate([zidx, np.arange(n, N, dtype=np.int64)])
        s_ptr, s_idx, s_w = _hk.sub_model(
            smdp._arrays.indptr, smdp._arrays.indices, smdp._arrays.weights, zidx, n, N, C
        )
        sub = SMDP._wrap_unchecked(  # built by hmdp's kernels; checked on first use by a flat solver
            indptr=s_ptr,
            indices=s_idx,
            weights=s_w,
            rewards=np.ascontiguousarray(smdp.rewards[ids]),
            terminal=smdp.terminal[ids],
            terminal_values=smdp.terminal_values[ids],
            available=smdp.available[ids],
        )
        _, vz, iterations, converged = _gauss_seidel(sub, m, tol, max_iter)
        v = scr.get("v", (N,))  # read at Z and the exits only
        v[ids] = vz
        pz = _hk.closed_form_policy(s_ptr, s_idx, s_w, sub._arrays.rewards, sub._arrays.available, m, C, vz)
        rz, ez, kz = _evaluate(sub, m, C, pz, need_kernel, name, rows=zidx)
        real[zidx] = rz
        extra[zidx] = ez
        zmark[zidx] = True
        zpos[zidx] = np.arange(m, dtype=zpos.dtype)
        zk = kz if kz is not None else sp.csr_matrix((m, ne))
    else:
        v = smdp._arrays.terminal_values
        pz = np.zeros(0, dtype=np.int64)
        zk = sp.csr_matrix((0, ne))
    tv = np.ascontiguousarray(smdp.terminal_values[n:])
    # no exit value (Taxi's Root and Get: no pseudo-reward): the objective is the real value
    with_extra = bool(tv.any()) or bool(extra[zidx].any())
    zk_ptr = zk.indptr.astype(np.int64, copy=False)
    policy, kp, ki, kv = _hk.split_pass(
        smdp._arrays.indptr,
        smdp._arrays.indices,
        smdp._arrays.weights,
        smdp._arrays.rewards,
        smdp._arrays.available,
        n,
        C,
        v,
        zmark,
        zpos,
        pz,
        real,
        extra,
        zk_ptr,
        zk.indices,
        zk.data,
        tv,
        with_extra,
        need_kernel,
        _KERNEL_EPS,
    )
    kernel = sp.csr_matrix((kv, ki, kp), shape=(n, ne)) if need_kernel else None
    return policy, iterations, converged, (real, real + extra if with_extra else real, kernel)


def _gauss_seidel(
    smdp: SMDP, n: int, tol: float, max_iter: int, order: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Optimal values of a model (first ``n`` states active) by Gauss-Seidel, and its greedy policy.

    The sweeps, start values and stopping rule of ``value_iteration(method="gauss-seidel")``
    (states by distance to the exits, from a lower bound of V*, until the contraction bound
    meets ``tol``) without its per-model set-up; models it treats specially (undiscounted
    rows, ``tol = 0``, a state with no available action) go to it. Returns ``(policy [n],
    values [N], sweeps, converged)``.
    """
    N, C = smdp.n_states, smdp.n_actions
    k = smdp._arrays  # the arrays behind the read-only fields (their kernel types)
    ind, idx, w, R, avail = k.indptr, k.indices, k.weights, k.rewards, k.available
    rho, r_min, stuck = _hk.discount_bounds(ind, idx, w, R, avail, n, C)
    if stuck >= 0 or rho >= UNDISCOUNTED or not tol > 0 or n == 0:
        res = value_iteration(smdp, tol=tol, max_iter=max_iter, method=_VI_METHOD, n_threads=_threads(N))
        return np.ascontiguousarray(res.policy[:n], dtype=np.int64), res.values, res.iterations, res.converged
    if order is None:
        order = _hk.bfs_order(ind, idx, w, avail, n, N, C)
    v = smdp.terminal_values.copy()
    v[:n] = r_min / (1.0 - rho) + min(0.0, float(v.min()))
    coef = rho / (1.0 - rho)
    it, res_, conv, policy = _hk.gs_solve(
        ind, idx, w, R, avail, n, C, order, v, coef, float(tol), int(max_iter)
    )
    if not conv:
        not_converged("value_iteration", int(it), coef * float(res_), tol, False)
    return policy, v, int(it), bool(conv)


def _evaluate(
    smdp: SMDP,
    n: int,
    C: int,
    policy: np.ndarray,
    need_kernel: bool,
    name: str,
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix | None]:
    """Exact real value, the exits' share of the objective and the exit kernel of a deterministic policy.

    Returns ``(real, extra, kernel)``: the objective value is ``real + extra``. The policy's
    chain is split like the optimal solve's: ``Z``, the states some other state's row leads
    to (all states when that is most of them), and the rest, which follow from ``Z`` in closed
    form. ``Z`` is evaluated in one pass successors first when the chain on it is acyclic
    (navigation: shortest paths), else by a sparse LU factorization. ``rows``: the abstract
    state row of each state, for messages (default: the state itself).
    """
    N = smdp.n_states
    ne = N - n
    pol = np.ascontiguousarray(policy, dtype=np.int64)
    r = np.ascontiguousarray(smdp.rewards[np.arange(n), pol])
    tv = np.ascontiguousarray(smdp.terminal_values[n:])
    in_ptr, in_cols, in_data, ex_ptr, ex_cols, ex_data, pself, ex_tv, zmark, n_z = _hk.policy_rows(
        smdp._arrays.indptr, smdp._arrays.indices, smdp._arrays.weights, n, C, pol, tv
    )
    if n and float(pself.max()) >= 1.0 - 1e-12:
        s = int(np.flatnonzero(pself >= 1.0 - 1e-12)[0])
        s = s if rows is None else int(rows[s])
        raise ModelError(
            f"subtask {name!r}: its policy stays forever in abstract state row {s} (undiscounted self-loop); "
            f"its value is undefined"
        )
    everything = n_z >= 0.5 * n
    Z = np.arange(n, dtype=np.int64) if everything else np.flatnonzero(zmark)
    ev = (in_ptr, in_cols, in_data, ex_ptr, ex_cols, ex_data, pself, r, ex_tv)
    real = np.zeros(n)
    extra = np.zeros(n)
    k_start = np.zeros(n if need_kernel else 0, dtype=np.int64)
    k_len = np.zeros(n if need_kernel else 0, dtype=np.int64)
    k_cols = np.empty(max(16, ex_cols.size) if need_kernel else 0, dtype=np.int64)
    k_vals = np.empty(k_cols.size)
    used = 0
    if Z.size:
        order, count = _hk.peel(in_ptr, in_cols, Z, everything)
        if count == Z.size:  # acyclic on Z: one pass, each state after its successors
            k_cols, k_vals, used = _eval_rows(
                order, ev, real, extra, need_kernel, k_start, k_len, k_cols, k_vals, 0, ne
            )
        else:
            k_cols, k_vals, used = _lu_on_z(
                Z,
                everything,
                in_ptr,
                in_cols,
                in_data,
                ex_ptr,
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
                ne,
                name,
            )
    if not everything:  # the states outside Z, from Z in closed form
        rest = np.flatnonzero(~zmark)
        k_cols, k_vals, used = _eval_rows(
            rest, ev, real, extra, need_kernel, k_start, k_len, k_cols, k_vals, used, ne
        )
    kernel: sp.csr_matrix | None = None
    if need_kernel:
        kp, ki, kd = _hk.compact_rows(k_start, k_len, k_cols, k_vals)
        kernel = sp.csr_matrix((kd, ki, kp), shape=(n, ne))
    return real, extra, kernel


def _eval_rows(
    order: np.ndarray,
    ev: tuple[np.ndarray, ...],
    real: np.ndarray,
    extra: np.ndarray,
    need_kernel: bool,
    k_start: np.ndarray,
    k_len: np.ndarray,
    k_cols: np.ndarray,
    k_vals: np.ndarray,
    used: int,
    ne: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`_hk.eval_rows` over all of ``order``, growing the kernel buffers when they fill up."""
    start = 0
    while True:
        in_ptr, in_cols, in_data, ex_ptr, ex_cols, ex_data, pself, r, ex_tv = ev
        start, used = _hk.eval_rows(
            order,
            start,
            in_ptr,
            in_cols,
            in_data,
            ex_ptr,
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
            ne,
            _KERNEL_EPS,
        )
        if start >= order.size:
            return k_cols, k_vals, used
        grow = max(k_cols.size, ne, 16)
        k_cols = np.concatenate([k_cols, np.empty(grow, dtype=np.int64)])
        k_vals = np.concatenate([k_vals, np.empty(grow)])


def _lu_on_z(
    Z: np.ndarray,
    everything: bool,
    in_ptr: np.ndarray,
    in_cols: np.ndarray,
    in_data: np.ndarray,
    ex_ptr: np.ndarray,
    ex_cols: np.ndarray,
    ex_data: np.ndarray,
    pself: np.ndarray,
    r: np.ndarray,
    ex_tv: np.ndarray,
    real: np.ndarray,
    extra: np.ndarray,
    need_kernel: bool,
    k_start: np.ndarray,
    k_len: np.ndarray,
    ne: int,
    name: str,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Evaluate the states ``Z`` (closed under the policy's successors) by sparse LU factorizations.

    One factorization per group of the chain's connected components (the Nav bindings of a
    batch are separate systems): each right-hand side, an exit-kernel column above all, is
    then solved only on the states that can reach it. Fills ``real`` / ``extra`` at ``Z``
    and, with ``need_kernel``, returns the exit-kernel rows of ``Z`` as buffers for
    :func:`_hk.eval_rows` (``k_start`` / ``k_len`` filled).
    """
    label, nc = _hk.components(in_ptr, in_cols, Z, everything)
    if nc == 1:
        groups = [Z]
    else:
        by_comp = Z[np.argsort(label, kind="stable")]
        ends = np.cumsum(np.bincount(label, minlength=nc))
        # close a group once it holds _LU_GROUP states: few factorizations, short solves
        cuts = [0]
        for e in ends:
            if e - cuts[-1] >= _LU_GROUP:
                cuts.append(int(e))
        if cuts[-1] != Z.size:
            cuts.append(int(Z.size))
        groups = [by_comp[a:b] for a, b in itertools.pairwise(cuts)]
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    used = 0
    for zg in groups:
        mp, mi, md = _hk.z_system(in_ptr, in_cols, in_data, pself, zg, everything and nc == 1)
        m = int(zg.size)
        M = sp.csr_matrix((md, mi, mp), shape=(m, m)).tocsc()
        try:
            lu = spla.splu(M)
        except RuntimeError as exc:
            raise ModelError(
                f"subtask {name!r}: its policy never leaves some states (singular evaluation system): {exc}"
            ) from exc
        real[zg] = lu.solve(np.ascontiguousarray(r[zg]))
        extra[zg] = lu.solve(np.ascontiguousarray(ex_tv[zg])) if ne else 0.0
        if not need_kernel:
            continue
        kr: list[np.ndarray] = []
        kc: list[np.ndarray] = []
        kv: list[np.ndarray] = []
        if ne:
            bp, bi, bd = _hk.gather_rows(ex_ptr, ex_cols, ex_data, zg)
            B = sp.csr_matrix((bd, bi, bp), shape=(m, ne)).tocsc()
            # one right-hand side at a time: multi-column triangular solves go through threaded BLAS,
            # which on a busy machine costs far more than the arithmetic
            for j in np.flatnonzero(np.diff(B.indptr)):
                rhs = np.zeros(m)
                rhs[B.indices[B.indptr[j] : B.indptr[j + 1]]] = B.data[B.indptr[j] : B.indptr[j + 1]]
                x = lu.solve(rhs)
                # exit-kernel entries are discounted probabilities (>= 0); the LU solve can leave
                # rounding negatives of 1e-15 (Taxi 20x20 under a learned Nav policy), which no
                # model may hold: they go with the tiny entries
                keep = np.flatnonzero(x >= _KERNEL_EPS)
                kr.append(keep)
                kc.append(np.full(keep.size, j, dtype=np.int64))
                kv.append(x[keep])
        if kr:
            KZ = sp.csr_matrix((np.concatenate(kv), (np.concatenate(kr), np.concatenate(kc))), shape=(m, ne))
        else:
            KZ = sp.csr_matrix((m, ne))
        KZ.sort_indices()
        k_start[zg] = used + KZ.indptr[:-1]
        k_len[zg] = np.diff(KZ.indptr)
        cols.append(KZ.indices.astype(np.int64))
        vals.append(KZ.data.astype(np.float64))
        used += int(KZ.nnz)
    if not need_kernel:
        return np.empty(0, dtype=np.int64), np.empty(0), 0
    # room for the closed-form rows after them
    cap = used + max(16, ex_cols.size)
    k_cols = np.empty(cap, dtype=np.int64)
    k_vals = np.empty(cap)
    k_cols[:used] = np.concatenate(cols) if cols else 0
    k_vals[:used] = np.concatenate(vals) if vals else 0.0
    return k_cols, k_vals, used
