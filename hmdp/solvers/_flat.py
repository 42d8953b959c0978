"""Value iteration, policy evaluation and policy iteration on the weight form.

All three work on ``Q(s, a) = R(s, a) + sum_s' W(s, a, s') V(s')`` with
``W = gamma * T`` for a flat :class:`~hmdp.TabularMDP` and the discounted exit
kernel of a macro action for a subtask :class:`~hmdp.SMDP` (rows summing to less
than 1); terminal states keep their fixed value. The stopping rules and what
they guarantee are derived in :mod:`hmdp.solvers._common`.

References
----------
Puterman, M. L. (1994). *Markov Decision Processes*, sections 6.3 (value
iteration), 6.4 (policy iteration), 6.5 (modified policy iteration), 6.6.3 (bounds).
MacQueen, J. (1966). A modified dynamic programming method for Markovian decision
problems. *J. Math. Anal. Appl.* 14, 38-43.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp

from hmdp._errors import ModelError, ModelTypeError
from hmdp.solvers import _kernels
from hmdp.solvers._common import (
    UNDISCOUNTED,
    Prepared,
    StopRule,
    SweepBound,
    certificate,
    check_choice,
    check_policy,
    check_proper,
    check_tol,
    check_vector,
    chunked,
    chunked_map,
    compiled_to_bound,
    future_steps,
    macqueen,
    not_converged,
    overflowed,
    policy_matrix,
    policy_rho,
    policy_solve,
    prepare,
    rho_slack,
    rounding_error,
    settle,
    sweep_bound,
    threads,
    use_parallel,
)
from hmdp.solvers._openmp import start_numba_threads
from hmdp.solvers._results import PolicyIterationResult, ValueIterationResult

__all__ = ["policy_evaluation", "policy_iteration", "value_iteration"]

K: Any = _kernels  # numba dispatchers: their signatures are known only at call time

logger = logging.getLogger("hmdp.solvers")

#: states per Gauss-Seidel block above which the sweep is split into blocks run in parallel
_GS_BLOCK_THRESHOLD = 65_536
_GS_BLOCKS = 16


def _start_values(prep: Prepared, values0: Any) -> np.ndarray:
    if values0 is None:
        v = np.zeros(prep.n_states)
    else:
        v = check_vector(values0, prep.n_states, "values0")
    v[prep.terminal] = prep.terminal_values[prep.terminal]
    return v


def _q_and_policy(prep: Prepared, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.empty((prep.n_states, prep.n_actions))
    chunked_map(prep, K.q_range, K.q_values, *prep.hard_args, v, q)
    policy = np.argmax(q, axis=1).astype(np.int64)
    term = prep.terminal
    if term.any():
        policy[term] = np.argmax(prep.available[term], axis=1)
    return q, policy


def _onehot(prep: Prepared, policy: np.ndarray) -> np.ndarray:
    probs = np.zeros((prep.n_states, prep.n_actions))
    probs[np.arange(prep.n_states), policy] = 1.0
    return probs


class _Sweeper:
    """Jacobi Bellman sweeps with the stopping rule of :mod:`hmdp.solvers._common`.

    ``greedy=True`` also records the greedy action of each sweep in ``self.greedy`` (needed
    by modified policy iteration and by the gamma = 1 certificate; slightly slower).
    """

    def __init__(self, prep: Prepared, tol: float, greedy: bool = False) -> None:
        self.prep = prep
        self.tol = tol
        self.out = np.empty(prep.n_states)
        self.greedy = np.zeros(prep.n_states, dtype=np.int64)
        self.undiscounted = prep.rho_hi >= UNDISCOUNTED
        self.record = greedy or self.undiscounted
        self.kernels = K.hard_sweeps(prep.scattered, self.record)  # (serial, parallel), picked once
        self.steps_estimate = 1.0  # gamma = 1: last computed expected further steps of a greedy policy
        self.rule = StopRule(prep, tol)

    def sweep(self, v: np.ndarray) -> tuple[np.ndarray, float, float]:
        """``T v`` (a new buffer swapped with ``v``), and min / max of ``T v - v`` off terminals."""
        p = self.prep
        serial, par = self.kernels
        if self.record:
            dmin, dmax = chunked(p, serial, par, *p.hard_args, v, self.out, self.greedy)
        else:
            dmin, dmax = chunked(p, serial, par, *p.hard_args, v, self.out)
        new, self.out = self.out, v
        return new, dmin, dmax

    def check(
        self, v: np.ndarray, dmin: float, dmax: float, certify: bool, shown: bool = False
    ) -> tuple[SweepBound, str, float]:
        """Apply the stopping rule after a sweep that returned ``v``: ``(bound, status, shown bound)``.

        ``status``: ``"met"``, ``"floor"`` or ``""`` (:class:`StopRule`); ``shown``: also return
        the rounded bound where the rule did not compute it (a callback's value), else ``bound``'s.
        """
        p, tol = self.prep, self.tol
        if not np.isfinite(dmin):  # no non-terminal state
            return _ZERO_BOUND, ("met" if tol > 0 else ""), 0.0
        if not self.undiscounted:
            b, status = self.rule.check(dmin, dmax, v)
            if shown and b.floor == 0.0 and not status:
                return b, status, self.rule.rounded(dmin, dmax, v).bound
            return b, status, b.bound
        res = max(abs(dmin), abs(dmax))
        if certify and res * self.steps_estimate <= tol:
            n = future_steps(p, _onehot(p, self.greedy))
            if n is None:  # the greedy policy is improper: keep iterating
                self.steps_estimate *= 2.0
                return _NO_BOUND, "", np.inf
            self.steps_estimate = n
            b, status = settle(certificate(res, n, rounding_error(p, v, res)), tol)
            return b, status, b.bound
        return _NO_BOUND, "", np.inf

    def final(self, v: np.ndarray, dmin: float, dmax: float) -> SweepBound:
        """Return the rounded bound of the last sweep (a result that stopped without meeting ``tol``)."""
        if self.undiscounted:
            return _NO_BOUND
        return sweep_bound(self.prep, dmin, dmax, v)


#: no bound available (gamma = 1 before the certificate)
_NO_BOUND = SweepBound(0.0, np.inf, np.inf, 0.0, np.inf)
#: nothing to bound (no non-terminal state)
_ZERO_BOUND = SweepBound(0.0, 0.0, 0.0, 0.0, 0.0)


def value_iteration(
    model: Any,
    *,
    tol: float = 1e-8,
    max_iter: int = 10_000,
    method: str = "jacobi",
    values0: np.ndarray | None = None,
    strict: bool = False,
    n_threads: int | None = None,
    callback: Callable[[int, float], object] | None = None,
) -> ValueIterationResult:
    """Optimal values by value iteration, with a guaranteed error bound.

    Parameters
    ----------
    model : TabularMDP or SMDP
        A flat MDP (``W = gamma * T``) or a subtask SMDP in weight form.
    tol : float
        Stop once ``||values - V*||_inf <= tol`` is guaranteed. ``tol = 0`` runs exactly
        ``max_iter`` sweeps, returns the plain iterate and reports ``converged=False``
        (without a warning: the caller asked for a fixed number of sweeps).
    max_iter : int
        Most sweeps to run.
    method : {"jacobi", "gauss-seidel"}
        ``"jacobi"``: one iteration is one full Jacobi sweep ``V_{k+1} = T V_k`` from
        ``V_0 = 0``; the stopping rule is the two-sided MacQueen bound and the returned
        values are the last iterate shifted by its midpoint (a constant over the
        non-terminal states), which converges with the span of ``T V - V``.
        ``"gauss-seidel"``: in-place sweeps stopped by the sup-norm contraction bound,
        started (without ``values0``) from a lower bound of V* (``min(0, r_min) / (1 - gamma)``
        off terminal states), so the iterates stay below V* (monotonicity). With terminal states,
        states are visited by breadth-first distance to them (reverse transitions;
        serial): from a lower bound this carries the terminal values back along shortest
        paths in one sweep (deterministic Taxi converges in two or three sweeps).
        Without terminal states, in index order, in blocks run in parallel for
        S >= 65536 (each block reads the new values of its own states and the sweep's
        old values of the others, so results do not depend on the thread count).
    values0 : array, shape (S,), optional
        Start values instead of 0 (terminal entries are replaced by their fixed values).
        (``"gauss-seidel"`` otherwise starts from a lower bound, see above.)
    strict : bool
        Raise :class:`~hmdp.ConvergenceError` instead of warning
        (:class:`~hmdp.ConvergenceWarning`) when ``max_iter`` is reached first.
    n_threads : int, optional
        Numba threads for the sweeps (default: all).
    callback : callable, optional
        ``callback(iteration, bound)`` after every sweep, with the current guaranteed bound
        on ``||values - V*||_inf`` (``inf`` while none is available, e.g. gamma = 1 before the
        certificate); its return value is ignored (progress display: ``hmdp solve``).
        Without a callback, Jacobi sweeps on models below the parallel threshold run in one
        compiled call (no per-sweep Python overhead).

    Returns
    -------
    ValueIterationResult
        ``values`` [S], ``q`` [S, A] (``-inf`` for unavailable actions), ``policy`` [S],
        ``iterations``, ``converged``, ``residual``, ``error_bound``.

    Warns
    -----
    ValueOverflowWarning
        When the values leave the float64 range (rewards too large for the discount):
        the result then has ``converged=False`` and ``error_bound=inf`` (``strict``:
        :class:`~hmdp.ConvergenceError` instead).

    Notes
    -----
    With gamma = 1 (rows keeping all their weight among non-terminal states) no
    contraction bound exists; see :mod:`hmdp.solvers._common` for the certificate used
    there and what it guarantees.
    """
    prep = prepare(model)
    tol, max_iter = check_tol(tol, max_iter)
    method = check_choice("method", method, ("jacobi", "gauss-seidel"))
    v = _start_values(prep, values0)
    if method == "gauss-seidel" and values0 is None and prep.rho_hi < UNDISCOUNTED:
        v[~prep.terminal] = prep.lower_bound()
    # an overflow (the shift past float64's range included) is reported by the result, not numpy
    with threads(n_threads), np.errstate(over="ignore", invalid="ignore"):
        if method == "jacobi":
            v, it, res, bound, conv, floor = _vi_jacobi(prep, v, tol, max_iter, callback)
        else:
            v, it, res, bound, conv, floor = _vi_gauss_seidel(prep, v, tol, max_iter, callback)
        q, policy = _q_and_policy(prep, v)
    logger.debug("value_iteration(%s): %d sweeps, residual %.3g, bound %.3g", method, it, res, bound)
    if overflowed("value_iteration", v, strict, saturated=not np.isfinite(floor)):
        conv, bound = False, np.inf
    elif not conv and tol > 0:
        not_converged("value_iteration", it, bound, tol, strict, floor)
    return ValueIterationResult(
        values=v,
        q=q,
        policy=policy,
        iterations=it,
        converged=conv,
        residual=res,
        error_bound=bound,
        method=method,
    )


def _vi_jacobi(
    prep: Prepared, v: np.ndarray, tol: float, max_iter: int, callback: Any = None
) -> tuple[np.ndarray, int, float, float, bool, float]:
    """Run Jacobi VI from ``v``: ``(values, sweeps, residual, bound, converged, rounding floor)``."""
    sw = _Sweeper(prep, tol)
    dmin = dmax = 0.0
    it = 0
    status = ""
    b = _NO_BOUND
    if callback is None and not sw.undiscounted and not use_parallel(prep):
        # small model: the sweeps and the exact-arithmetic test in one compiled call, driven by
        # the same stopping rule as the loop below (StopRule)
        c_lo = prep.rho_lo / (1.0 - prep.rho_lo)
        c_hi = prep.rho_hi / (1.0 - prep.rho_hi)
        solve = K.vi_solve_far if prep.scattered else K.vi_solve
        out = sw.out
        it, dmin, dmax, got, status = compiled_to_bound(
            lambda target, n: solve(*prep.hard_args, v, out, c_lo, c_hi, target, n), sw.rule, v, max_iter
        )
        if got is not None:
            b = got
        elif tol > 0:  # no non-terminal state
            b, status = _ZERO_BOUND, "met"
    else:
        for it in range(1, max_iter + 1):
            v, dmin, dmax = sw.sweep(v)
            if tol > 0 or callback is not None:
                b, status, shown = sw.check(v, dmin, dmax, certify=tol > 0, shown=callback is not None)
                if callback is not None:
                    callback(it, float(shown))
                if status:
                    break
    if status == "met":
        v[~prep.terminal] += b.shift
        return v, it, _res(dmin, dmax), b.bound, True, 0.0
    stalled = b.floor if status == "floor" else 0.0
    b = sw.final(v, dmin, dmax)
    if tol > 0 and np.isfinite(b.bound):
        v[~prep.terminal] += b.shift
        return v, it, _res(dmin, dmax), b.bound, False, stalled
    return v, it, _res(dmin, dmax), b.raw, False, stalled


def _res(dmin: float, dmax: float) -> float:
    return max(abs(dmin), abs(dmax)) if np.isfinite(dmin) else 0.0


def _vi_gauss_seidel(
    prep: Prepared, v: np.ndarray, tol: float, max_iter: int, callback: Any = None
) -> tuple[np.ndarray, int, float, float, bool, float]:
    """Run Gauss-Seidel VI from ``v``: ``(values, sweeps, residual, bound, converged, rounding floor)``."""
    nb = 1 if prep.n_states < _GS_BLOCK_THRESHOLD else _GS_BLOCKS
    order = prep.gs_order() if prep.terminal.any() else None
    v_old = np.empty_like(v)
    dabs = np.empty(nb)
    rho = prep.rho_hi
    c = rho / (1.0 - rho) if rho < UNDISCOUNTED else np.inf
    sw = _Sweeper(prep, tol)
    res = np.inf
    bound = np.inf
    floor = 0.0
    it = 0
    while it < max_iter:
        it += 1
        if order is not None:
            res = float(K.gs_ordered(*prep.hard_args, order, v))
        elif nb == 1:
            res = float(K.gs_range(*prep.hard_args, v, v, 0, prep.n_states))
        else:
            start_numba_threads()  # a parallel launch without use_parallel: keep other OpenMP users' count
            K.gs_sweep(*prep.hard_args, v, v_old, nb, dabs)
            res = float(dabs.max())
        if not sw.undiscounted:
            # ||V' - V*|| <= (rho ||V' - V|| + delta) / (1 - rho), delta the sweep's rounding
            exact = c * res
            rounded = functools.partial(_gs_rounded, prep, v, res, exact)
            b, status = sw.rule.decide(SweepBound(0.0, exact, exact, 0.0, exact), rounded)
            bound, floor = b.bound, b.floor
            if callback is not None:
                callback(it, float(bound if status or b.floor > 0 else rounded().bound))
            if status:
                return v, it, res, bound, status == "met", floor if status == "floor" else 0.0
        elif tol > 0 and res * sw.steps_estimate <= tol and it < max_iter:
            # gamma = 1: certify with one Jacobi sweep (counted) and the greedy policy's steps
            it += 1
            v, dmin, dmax = sw.sweep(v)
            res = _res(dmin, dmax)
            b, status, _ = sw.check(v, dmin, dmax, certify=True)
            bound, floor = b.bound, b.floor
            if callback is not None:
                callback(it, float(bound))
            if status:
                return v, it, res, bound, status == "met", floor if status == "floor" else 0.0
        elif callback is not None:
            callback(it, float(bound))
    if not sw.undiscounted and np.isfinite(res):
        bound = _gs_rounded(prep, v, res, c * res).bound
    return v, it, res, bound, False, 0.0


def _gs_rounded(prep: Prepared, v: np.ndarray, res: float, exact: float) -> SweepBound:
    """Return the rounded contraction bound of a Gauss-Seidel sweep (``exact = rho / (1 - rho) * res``)."""
    rho = prep.rho_hi + rho_slack(prep, prep.rho_hi)
    floor = rounding_error(prep, v, res) / (1.0 - rho)
    bound = rho / (1.0 - rho) * res + floor
    return SweepBound(0.0, bound, bound, floor, exact)


# ---- policy evaluation -------------------------------------------------------------------------
def policy_evaluation(
    model: Any,
    policy: np.ndarray,
    *,
    method: str = "exact",
    tol: float = 1e-10,
    max_iter: int = 100_000,
    strict: bool = False,
    n_threads: int | None = None,
) -> np.ndarray:
    """Values of a fixed policy, ``v = (I - P_pi)^{-1} r_pi``.

    Parameters
    ----------
    model : TabularMDP or SMDP
    policy : int array, shape (S,), or float array, shape (S, A)
        Action per state, or action probabilities (rows sum to 1, no mass on unavailable
        actions). Entries at terminal states are ignored.
    method : {"exact", "iterative"}
        ``"exact"``: a sparse direct solve of ``(I - P_pi) v = r_pi`` (SuperLU). ``"iterative"``:
        Jacobi sweeps ``v <- r_pi + P_pi v`` from 0 with the two-sided bound of
        :mod:`hmdp.solvers._common` (for large S, where a factorization fills in).
    tol, max_iter, strict
        Iterative mode only: guaranteed ``||v - v_pi||_inf <= tol``; at ``max_iter`` warn
        (:class:`~hmdp.ConvergenceWarning`) or, with ``strict``, raise ``ConvergenceError``.
    n_threads : int, optional
        Numba threads (iterative mode).

    Returns
    -------
    ndarray, shape (S,)
        ``v_pi``; terminal states hold their fixed value.

    Raises
    ------
    ModelError
        For a malformed policy (the message names the state), or, with undiscounted rows
        (gamma = 1), for a policy that never terminates from some state.

    Warns
    -----
    ValueOverflowWarning
        When the values leave the float64 range; they are returned as they are (inf / nan)
        (``strict``: :class:`~hmdp.ConvergenceError` instead).
    """
    prep = prepare(model)
    method = check_choice("method", method, ("exact", "iterative"))
    tol, max_iter = check_tol(tol, max_iter)
    det, probs = check_policy(prep, policy)
    lo_rho, hi_rho = policy_rho(prep, probs)
    if hi_rho >= UNDISCOUNTED:
        check_proper(policy_matrix(prep, probs), prep.terminal, "the policy")
    if method == "exact":
        v = _evaluate_exact(prep, probs)
        if strict:
            overflowed("policy_evaluation", v, strict)
        return v
    with threads(n_threads):
        v, it, bound, conv, floor = _evaluate_iterative(prep, det, probs, tol, max_iter, lo_rho, hi_rho)
    if (
        not overflowed("policy_evaluation", v, strict, saturated=not np.isfinite(floor))
        and not conv
        and tol > 0
    ):
        not_converged("policy_evaluation", it, bound, tol, strict, floor)
    return v


def _evaluate_exact(prep: Prepared, probs: np.ndarray) -> np.ndarray:
    r = np.einsum("sa,sa->s", np.where(prep.active, prep.rewards, 0.0), probs)
    r[prep.terminal] = prep.terminal_values[prep.terminal]
    what = "policy evaluation: the linear system (I - P_pi) v = r_pi"
    v = policy_solve(prep, probs, r, transpose=False, what=what)
    # terminal rows are v = tv; a solve whose values overflow spreads nan to them, so reset them
    v[prep.terminal] = prep.terminal_values[prep.terminal]
    return v


def _evaluate_iterative(
    prep: Prepared,
    det: np.ndarray | None,
    probs: np.ndarray,
    tol: float,
    max_iter: int,
    rho_lo: float,
    rho_hi: float,
) -> tuple[np.ndarray, int, float, bool, float]:
    """Evaluate by sweeps: ``(values, sweeps, bound, converged, rounding floor)``."""
    S = prep.n_states
    v = np.zeros(S)
    v[prep.terminal] = prep.terminal_values[prep.terminal]
    out = np.empty(S)
    head = prep.hard_args
    kernels = K.policy_sweeps(prep.scattered)
    steps = future_steps(prep, probs) if rho_hi >= UNDISCOUNTED else None
    b = _NO_BOUND
    dmin = dmax = 0.0
    rule = StopRule(prep, tol)
    for it in range(1, max_iter + 1):
        if det is not None:
            dmin, dmax = chunked(prep, *kernels, *head, det, v, out)
        else:
            dmin, dmax = chunked(prep, K.stochastic_range, K.stochastic_policy_sweep, *head, probs, v, out)
        v, out = out, v
        if not np.isfinite(dmin):
            return v, it, 0.0, True, 0.0
        exact = _policy_bound(prep, v, dmin, dmax, rho_lo, rho_hi, steps, rounded=False)
        rounded = functools.partial(_policy_bound, prep, v, dmin, dmax, rho_lo, rho_hi, steps, rounded=True)
        b, status = rule.decide(exact, rounded)
        if status:
            if status == "met":
                v[~prep.terminal] += b.shift
            return v, it, b.bound, status == "met", b.floor if status == "floor" else 0.0
    if max_iter > 0:
        b = _policy_bound(prep, v, dmin, dmax, rho_lo, rho_hi, steps, rounded=True)
    if tol > 0 and np.isfinite(b.bound):
        v[~prep.terminal] += b.shift
    return v, max_iter, b.bound, False, 0.0


def _policy_bound(
    prep: Prepared,
    v: np.ndarray,
    dmin: float,
    dmax: float,
    rho_lo: float,
    rho_hi: float,
    steps: float | None,
    rounded: bool,
) -> SweepBound:
    """Bound on ``v + shift - v_pi`` after a policy sweep (``v' - v_pi = sum_k P^k d`` exactly)."""
    if rho_hi < UNDISCOUNTED:
        return sweep_bound(prep, dmin, dmax, v if rounded else None, rho=(rho_lo, rho_hi))
    res = max(abs(dmin), abs(dmax))
    delta = rounding_error(prep, v, res) if rounded else 0.0
    return certificate(res, steps if steps is not None else np.inf, delta)


# ---- policy iteration --------------------------------------------------------------------------
def policy_iteration(
    model: Any,
    *,
    evaluation: str = "exact",
    max_iter: int = 1_000,
    tol: float = 1e-8,
    eval_sweeps: int = 10,
    policy0: np.ndarray | None = None,
    strict: bool = False,
    n_threads: int | None = None,
    callback: Callable[[int, float], object] | None = None,
) -> PolicyIterationResult:
    """Optimal policy by (modified) policy iteration.

    Parameters
    ----------
    model : TabularMDP or SMDP
    evaluation : {"exact", "modified"}
        ``"exact"``: Howard's policy iteration, each policy evaluated by a sparse direct
        solve; stops when the greedy policy no longer changes (ties keep the current
        action). ``"modified"``: modified policy iteration (Puterman 6.5): one full
        Bellman sweep (improvement) then ``eval_sweeps`` sweeps of the greedy policy
        (cheap: one row per state), stopped by the two-sided bound of the full sweep.
    max_iter : int
        Most improvement steps.
    tol : float
        Modified mode: guaranteed ``||values - V*||_inf <= tol`` at stop.
    eval_sweeps : int
        Partial evaluation sweeps per improvement (modified mode).
    policy0 : int array, shape (S,), optional
        Starting policy (exact mode). Default: greedy for zero values; with gamma = 1 a
        proper policy (each state steps toward a terminal state with positive probability).
    strict : bool
        Raise :class:`~hmdp.ConvergenceError` instead of warning at ``max_iter``.
    n_threads : int, optional
        Numba threads.
    callback : callable, optional
        ``callback(iteration, bound)`` after every improvement step, with the guaranteed
        bound on ``||values - V*||_inf`` of that step (exact mode: of the evaluated policy's
        values; ``inf`` while none is available); its return value is ignored.

    Returns
    -------
    PolicyIterationResult
    """
    prep = prepare(model)
    evaluation = check_choice("evaluation", evaluation, ("exact", "modified"))
    tol, max_iter = check_tol(tol, max_iter)
    if isinstance(eval_sweeps, bool) or not isinstance(eval_sweeps, (int, np.integer)):
        raise ModelTypeError(f"eval_sweeps must be an int; got {type(eval_sweeps).__name__}")
    if eval_sweeps < 0:
        raise ModelError(f"eval_sweeps must be >= 0; got {eval_sweeps}")
    with threads(n_threads):
        if evaluation == "exact":
            return _pi_exact(prep, policy0, max_iter, strict, callback)
        return _pi_modified(prep, tol, max_iter, int(eval_sweeps), strict, callback)


def _proper_policy(prep: Prepared) -> np.ndarray:
    """Build a proper policy: each state steps toward a terminal state with positive probability."""
    S, A = prep.n_states, prep.n_actions
    W = prep.weight_matrix()
    W = sp.csr_matrix((np.ones_like(prep.weights), W.indices, W.indptr), shape=W.shape)
    known = prep.terminal.copy()
    policy = np.zeros(S, dtype=np.int64)
    active = prep.active
    while not known.all():
        hits = (W @ known.astype(np.float64)).reshape(S, A) > 0
        ok = hits & active & ~known[:, None]
        new = ok.any(axis=1)
        if not new.any():
            s = int(np.flatnonzero(~known)[0])
            raise ModelError(f"state {s} cannot reach a terminal state under any policy (gamma = 1)")
        policy[new] = np.argmax(ok[new], axis=1)
        known |= new
    return policy


def _exact_bound(prep: Prepared, v: np.ndarray, q: np.ndarray, policy: np.ndarray) -> float:
    """Bound on ``||v - V*||_inf`` from the Bellman residual of a policy's exact values."""
    term = prep.terminal
    d = np.where(term, 0.0, q.max(axis=1) - v)
    nonterm = ~term
    if not nonterm.any():
        return 0.0
    res = float(np.abs(d).max())
    delta = rounding_error(prep, v, res)  # of the greedy backup q.max(axis=1)
    if prep.rho_hi >= UNDISCOUNTED:
        n = future_steps(prep, _onehot(prep, policy))
        return (res + delta) * (n if n is not None else np.inf) + delta
    eps = rho_slack(prep, prep.rho_hi)
    lo, hi = macqueen(
        float(d[nonterm].min()), float(d[nonterm].max()), prep.rho_lo - eps, prep.rho_hi + eps, delta
    )
    return max(abs(lo), abs(hi))


def _pi_exact(
    prep: Prepared, policy0: Any, max_iter: int, strict: bool, callback: Any = None
) -> PolicyIterationResult:
    undiscounted = prep.rho_hi >= UNDISCOUNTED
    if policy0 is not None:
        policy, _ = check_policy(prep, policy0)
        if policy is None:
            raise ModelError("policy0 must be deterministic: shape (S,) of action indices")
    elif undiscounted:
        policy = _proper_policy(prep)
    else:
        _, policy = _q_and_policy(prep, np.where(prep.terminal, prep.terminal_values, 0.0))
    term = prep.terminal
    conv = False
    it = 0
    v = q = None
    for it in range(1, max_iter + 1):
        probs = _onehot(prep, policy)
        if undiscounted:
            check_proper(policy_matrix(prep, probs), term, f"policy iteration step {it}: the policy")
        v = _evaluate_exact(prep, probs)
        q, greedy = _q_and_policy(prep, v)
        if not np.isfinite(v).all():  # overflow (warned by the solve): no policy to improve on
            break
        qmax = q.max(axis=1)
        current = q[np.arange(prep.n_states), policy]
        keep = current >= qmax - 1e-12 * (1.0 + np.abs(qmax))
        new = np.where(keep | term, policy, greedy)
        done = np.array_equal(new, policy)
        if callback is not None:
            callback(it, _exact_bound(prep, v, q, policy))
        if done:
            conv = True
            break
        policy = new
    assert v is not None and q is not None
    if overflowed("policy_iteration", v, strict):
        conv, bound = False, np.inf
    else:
        bound = _exact_bound(prep, v, q, policy)
        if not conv:
            not_converged("policy_iteration", it, bound, 0.0, strict)
    return PolicyIterationResult(
        values=v,
        q=q,
        policy=policy,
        iterations=it,
        evaluation_sweeps=0,
        converged=conv,
        error_bound=bound,
        evaluation="exact",
    )


def _pi_modified(
    prep: Prepared, tol: float, max_iter: int, m: int, strict: bool, callback: Any = None
) -> PolicyIterationResult:
    S = prep.n_states
    sw = _Sweeper(prep, tol, greedy=True)
    v = _start_values(prep, None)
    tmp = np.empty(S)
    head = prep.hard_args
    kernels = K.policy_sweeps(prep.scattered)  # the evaluation sweeps' (serial, parallel), picked once
    conv = False
    bound = np.inf
    sweeps = 0
    it = 0
    status = ""
    floor = 0.0
    for it in range(1, max_iter + 1):
        v, dmin, dmax = sw.sweep(v)
        if tol > 0 or callback is not None:
            b, status, shown = sw.check(v, dmin, dmax, certify=tol > 0, shown=callback is not None)
            bound, floor = b.bound, (b.floor if status == "floor" else 0.0)
            if callback is not None:
                callback(it, float(shown))
            if status == "met":
                with np.errstate(over="ignore"):  # an overflow is reported by the result, not numpy
                    v[~prep.terminal] += b.shift
                conv = True
                break
            if status:
                break
        greedy = sw.greedy
        for _ in range(m):
            chunked(prep, *kernels, *head, greedy, v, tmp)
            v, tmp = tmp, v
        sweeps += m
    if overflowed("policy_iteration", v, strict):
        conv, bound = False, np.inf
    elif not conv:
        b = sw.final(v, dmin, dmax)
        bound = b.bound if tol > 0 and np.isfinite(b.bound) else b.raw
        if tol > 0 and np.isfinite(b.bound):
            with np.errstate(over="ignore"):
                v[~prep.terminal] += b.shift  # as value iteration returns its values: shifted
        if overflowed("policy_iteration", v, strict, saturated=not np.isfinite(floor)):
            conv, bound = False, np.inf
        elif tol > 0:
            not_converged("policy_iteration", it, bound, tol, strict, floor)
    q, policy = _q_and_policy(prep, v)
    return PolicyIterationResult(
        values=v,
        q=q,
        policy=policy,
        iterations=it,
        evaluation_sweeps=sweeps,
        converged=conv,
        error_bound=bound,
        evaluation="modified",
    )
