"""Discounted state occupancy (expected visits) of a policy.

``mu = start (I - P_pi)^{-1} = sum_k start P_pi^k`` with
``P_pi(s, s') = sum_a pi(a|s) W(s, a, s')``: in the weight form the discount is
already in ``W``, so ``mu(s)`` counts discounted expected visits of ``s``. Terminal
states have empty rows: each arrival into one is counted once and nothing
continues from it. ``start`` may be any real vector (a signed ``nu_D`` in CHIRL's
gradient, :mod:`chirl._maxent`): ``mu`` is linear in it.

Finite horizon (a policy of shape (H, S, A), e.g. from
``soft_value_iteration(..., horizon=H)``): ``D_0 = start``,
``D_{t+1} = D_t P_{pi_t}`` and the result is ``sum_{t=0}^{H} D_t``, which is
imitation's ``mce_occupancy_measures`` ``Dcum`` when ``W = discount * T``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from hmdp._errors import ModelError
from hmdp.solvers import _horizon_kernels as HK
from hmdp.solvers import _kernels as K
from hmdp.solvers._cache import SolverCache, check_cache
from hmdp.solvers._common import (
    UNDISCOUNTED,
    Prepared,
    cheap_lu,
    check_choice,
    check_policy,
    check_proper,
    check_tol,
    check_vector,
    not_converged,
    policy_matrix,
    policy_solve,
    prepare,
    refine_transposed,
)

__all__ = ["occupancy"]


def occupancy(
    model: Any,
    policy: np.ndarray,
    start: np.ndarray,
    *,
    method: str = "exact",
    tol: float = 1e-10,
    max_iter: int = 100_000,
    strict: bool = False,
    per_step: bool = False,
    cache: SolverCache | None = None,
) -> np.ndarray:
    """Discounted expected visits ``mu = start (I - P_pi)^{-1}``.

    Parameters
    ----------
    model : TabularMDP or SMDP
    policy : int array (S,), float array (S, A), or float array (H, S, A)
        Deterministic, stochastic, or finite-horizon stochastic policy (rows over
        available actions sum to 1; entries at terminal states are ignored).
    start : float array, shape (S,)
        Start vector; may be signed.
    method : {"exact", "iterative", "auto"}
        ``"exact"``: direct solve of ``(I - P_pi)^T mu = start`` (dense LU for small or
        dense models, sparse SuperLU otherwise). ``"auto"``: exact where a sparse LU stays
        cheap (:func:`hmdp.solvers._common.cheap_lu`: grids, not random graphs), else
        iterative. ``"iterative"``:
        ``mu <- start + mu P_pi`` until ``||mu - mu*||_1 <= tol`` is guaranteed
        (tail bound ``rho / (1 - rho) ||start P^k||_1`` with ``rho`` the policy's largest
        row sum). Ignored for a finite-horizon policy.
    tol, max_iter, strict
        Iterative mode: tolerance, iteration limit, raise instead of warn at the limit.
    per_step : bool
        Finite horizon only: return the distributions ``D`` [H+1, S] instead of their sum.
    cache : SolverCache, optional
        An exact solve first tries iterative refinement on the sparse factor the cache holds
        (the last one of a soft solve or occupancy on this model, of a nearby policy): one sparse
        product and one triangular solve per step, until ``||mu - mu*||_1`` is guaranteed
        below ``1e-12 max(||mu||_1, ||start||_1)``
        (:func:`hmdp.solvers._common.refine_transposed`; discounted policies only). When the
        policies are too far apart for that to pay, it factors ``I - P_pi`` and keeps the
        factor there, for the next ``soft_value_iteration(method="auto", cache=...)`` to start
        its chord steps from (:class:`~hmdp.solvers.SolverCache`). Either way the answer is
        the exact one to rounding.

    Returns
    -------
    ndarray, shape (S,) (or (H+1, S) with ``per_step``)
    """
    prep = prepare(model)
    method = check_choice("method", method, ("exact", "iterative", "auto"))
    cache = check_cache(cache)
    tol, max_iter = check_tol(tol, max_iter)
    S = prep.n_states
    x0 = check_vector(start, S, "start")
    arr = np.asarray(policy)
    if arr.ndim == 3:
        return _finite_horizon(prep, arr, x0, per_step)
    if per_step:
        raise ModelError("per_step=True needs a finite-horizon policy of shape (H, S, A)")
    det, probs = check_policy(prep, policy)
    if method == "auto":
        method = "exact" if cheap_lu(prep) else "iterative"
    what = "occupancy: the linear system (I - P_pi)^T mu = start"
    if method == "exact":
        # no scipy policy matrix unless the properness check needs one; the solve assembles
        # I - P_pi itself and reuses the model's fill-reducing order (policy_solve)
        row_sums = np.einsum("sa,sa->s", np.where(prep.active, prep.total, 0.0), probs)
        rho = float(row_sums.max(initial=0.0))
        if rho >= UNDISCOUNTED:
            check_proper(policy_matrix(prep, probs), prep.terminal, "the policy")
        elif cache is not None:
            # the soft solve just before (same cache) factored a policy close to this one:
            # refine on its factor instead of factoring again, when that converges quickly; a
            # dense factor (at most 128 states, or dense rows) costs less to rebuild than the
            # refinement steps' overhead (GoalNav's 25-state CHIRL epochs: 10 % slower refining)
            kept = cache.factor(prep, what)
            if kept is not None and kept.perm is not None:
                x = refine_transposed(kept, probs, x0, rho)
                if x is not None:
                    return x
        keep = None if cache is None else cache.keep
        return policy_solve(prep, probs, x0, transpose=True, what=what, keep=keep)
    P = policy_matrix(prep, probs)
    rho = float(np.asarray(P.sum(axis=1)).max()) if P.nnz else 0.0
    if rho >= UNDISCOUNTED:
        check_proper(P, prep.terminal, "the policy")
    return _iterative(prep, P, det, probs, x0, rho, tol, max_iter, strict)


def _iterative(
    prep: Prepared,
    P: sp.csr_matrix,
    det: np.ndarray | None,
    probs: np.ndarray,
    x0: np.ndarray,
    rho: float,
    tol: float,
    max_iter: int,
    strict: bool,
) -> np.ndarray:
    S = prep.n_states
    if rho >= UNDISCOUNTED:
        import scipy.sparse.linalg as spla  # lazy (import time)

        # tail factor: max_s of expected further counted entries sum_{k>=1} P^k 1 (exact solve)
        y = spla.spsolve(sp.csc_matrix(sp.eye(S) - P), np.asarray(P.sum(axis=1)).ravel())
        factor = float(np.max(np.atleast_1d(y))) if S else 0.0
    else:
        factor = rho / (1.0 - rho)
    mu = x0.copy()
    delta = x0.copy()
    nxt = np.empty(S)
    bound = np.inf
    for _ in range(max_iter):
        if det is not None:
            K.push_forward_det(
                prep.indptr, prep.indices, prep.weights, prep.terminal, prep.n_actions, det, delta, nxt
            )
        else:
            K.push_forward(prep.indptr, prep.indices, prep.weights, prep.terminal, probs, delta, nxt)
        delta, nxt = nxt, delta
        mu += delta
        bound = float(np.abs(delta).sum()) * factor
        if tol > 0 and bound <= tol:
            return mu
        if not delta.any():
            return mu
    if tol > 0:
        not_converged("occupancy", max_iter, bound, tol, strict)
    return mu


def _finite_horizon(prep: Prepared, pi: np.ndarray, x0: np.ndarray, per_step: bool) -> np.ndarray:
    S, A = prep.n_states, prep.n_actions
    if pi.shape[1:] != (S, A) or pi.shape[0] < 1:
        raise ModelError(f"a finite-horizon policy must have shape (H, {S}, {A}); got {pi.shape}")
    H = pi.shape[0]
    D = np.empty((H + 1, S))
    bad = 0
    if pi.dtype.kind in "fiu" and pi.dtype != bool:  # all H steps in one call, checking pi on the way
        probs = np.ascontiguousarray(pi, dtype=np.float64)
        col_ptr, col_rows, col_weights = HK.transpose_weights(prep.indptr, prep.indices, prep.weights, S)
        bad = HK.pull_forward_fh(
            col_ptr, col_rows, col_weights, prep.terminal, prep.available, probs, x0, 1e-8, D, np.empty(S * A)
        )
    if bad >= 0:  # step by step: raises check_policy's message for the first invalid step
        D[0] = x0
        for t in range(H):
            try:
                _, probs_t = check_policy(prep, pi[t])
            except ModelError as exc:
                raise ModelError(f"policy at step {t}: {exc}") from None
            K.push_forward(prep.indptr, prep.indices, prep.weights, prep.terminal, probs_t, D[t], D[t + 1])
    return D if per_step else D.sum(axis=0)
