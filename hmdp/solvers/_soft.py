"""Soft (maximum-causal-entropy) value iteration.

With temperature ``t`` (Ziebart 2010, eqs. 9.1-9.3; the seed paper, section 3):

    Q(s, a) = r(s, a) + sum_s' W(s, a, s') V(s'),
    V(s)    = t log sum_{a available} exp(Q(s, a) / t),
    pi(a|s) = exp((Q(s, a) - V(s)) / t),

computed with a streaming, max-shifted log-sum-exp (no overflow for any reward
scale). Terminal states keep a fixed value: the model's ``terminal_values`` (0 for
a flat MDP), or their own reward ``r(s)`` when a state reward overrides the
model's rewards. Infinite horizon: Jacobi sweeps from ``V = 0`` to the fixed
point, stopped by the two-sided bound of :mod:`hmdp.solvers._common` (the soft
operator is convex in ``Q`` with gradient ``pi``, so the MacQueen argument
applies unchanged). Finite horizon ``H``: the backward recursion of imitation's
``mce_partition_fh`` (``Q_{H-1} = r``, ``Q_t = r + W V_{t+1}``), time-indexed.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from hmdp._errors import ConvergenceWarning, ModelError, ModelTypeError
from hmdp.solvers import _horizon_kernels as HK
from hmdp.solvers import _kernels as K
from hmdp.solvers._cache import SolverCache, check_cache
from hmdp.solvers._common import (
    UNDISCOUNTED,
    Prepared,
    StopRule,
    certificate,
    cheap_lu,
    check_choice,
    check_tol,
    check_vector,
    chunked,
    chunked_map,
    compiled_to_bound,
    future_steps,
    not_converged,
    overflowed,
    policy_factor,
    prepare,
    rounding_error,
    settle,
    threads,
    use_parallel,
)
from hmdp.solvers._results import SoftValueIterationResult

__all__ = ["soft_value_iteration"]


def _active_abs_max(prep: Prepared, rmask: np.ndarray) -> float:
    """``max |r|`` over the active pairs of the rewards a solve sweeps (the rounding term's)."""
    act = prep.active
    return float(np.abs(rmask[act]).max()) if act.any() else 0.0


def _rewards(prep: Prepared, rewards: Any) -> tuple[np.ndarray, np.ndarray]:
    """(rewards [S, A], terminal values [S]) after an optional override."""
    S, A = prep.n_states, prep.n_actions
    if rewards is None:
        return prep.rewards, prep.terminal_values
    r = np.asarray(rewards)
    if r.dtype.kind not in "fiu" or r.dtype == bool:
        raise ModelTypeError(f"rewards must be a float array; got dtype {r.dtype}")
    r = r.astype(np.float64)
    if r.shape == (S,):
        bad = ~np.isfinite(r)
        if bad.any():
            s = int(np.flatnonzero(bad)[0])
            raise ModelError(f"reward of state {s} is {float(r[s])!r}")
        R = np.ascontiguousarray(np.broadcast_to(r[:, None], (S, A)))
        return R, np.where(prep.terminal, r, 0.0)
    if r.shape == (S, A):
        bad = prep.active & ~np.isfinite(r)
        if bad.any():
            s, a = np.argwhere(bad)[0]
            raise ModelError(f"reward of state {s}, action {a} is {float(r[s, a])!r}")
        return np.ascontiguousarray(np.where(prep.active, r, 0.0)), prep.terminal_values
    raise ModelError(f"rewards must have shape (S,) = ({S},) or (S, A) = ({S}, {A}); got {r.shape}")


def soft_value_iteration(
    model: Any,
    *,
    rewards: np.ndarray | None = None,
    temperature: float = 1.0,
    tol: float = 1e-8,
    max_iter: int = 10_000,
    horizon: int | None = None,
    strict: bool = False,
    n_threads: int | None = None,
    values0: np.ndarray | None = None,
    callback: Callable[[int, float], object] | None = None,
    method: str = "value-iteration",
    cache: SolverCache | None = None,
) -> SoftValueIterationResult:
    """Soft values, soft Q and the maximum-entropy policy.

    Parameters
    ----------
    model : TabularMDP or SMDP
    rewards : float array, shape (S,) or (S, A), optional
        Overrides the model's rewards. A state reward ``r(s)`` gives
        ``Q(s, a) = r(s) + sum_s' W V(s')`` and a terminal state's value is ``r(s)``
        (received there, no continuation); ``r(s, a)`` gives ``Q = r(s, a) + ...`` with
        the model's terminal values. Default: the model's rewards and terminal values.
    temperature : float
        ``t > 0``; ``t -> 0`` approaches the hard max.
    tol, max_iter, strict
        Infinite horizon: stop once ``||values - V_soft*||_inf <= tol`` is guaranteed
        (values are the last iterate shifted by the bound's midpoint); ``tol = 0`` runs
        exactly ``max_iter`` sweeps without a shift or warning. At ``max_iter`` warn, or
        raise :class:`~hmdp.ConvergenceError` with ``strict``.
    horizon : int, optional
        Finite horizon ``H >= 1``: values [H, S], q and policy [H, S, A] for steps
        ``t = 0 .. H-1``, with ``Q_{H-1} = r`` and ``Q_t = r + W V_{t+1}``; this is
        imitation's ``mce_partition_fh`` when ``W = discount * T`` and ``r`` is a state
        reward, with terminal states held at their value at every step.
    n_threads : int, optional
        Numba threads.
    values0 : float array, shape (S,), optional
        Infinite horizon: start the sweeps from these values instead of 0 (terminal entries
        are replaced by their fixed values), e.g. the soft values of a nearby reward. The
        stopping rule and its guarantee hold from any start (Notes); a good start only
        takes fewer sweeps. Ignored with ``horizon``.
    callback : callable, optional
        Infinite horizon: ``callback(iteration, bound)`` after every sweep, with the current
        guaranteed bound on ``||values - V_soft*||_inf`` (``inf`` while none is available);
        its return value is ignored. Without a callback, models below the parallel
        threshold run all sweeps in one compiled call.
    method : {"value-iteration", "policy-iteration", "auto"}
        Infinite horizon. ``"value-iteration"``: Jacobi sweeps of the soft Bellman operator
        ``T`` (about ``log(tol) / log(gamma)`` sweeps). ``"policy-iteration"``: soft policy
        iteration, i.e. Newton's method on ``V = T V``: evaluate the soft policy ``pi`` of the
        current ``V`` exactly, ``(I - P_pi) V' = T V - P_pi V`` (one sparse LU), and repeat;
        it converges quadratically near the fixed point (5 to 7 solves from 0 on a 1024-state
        grid at gamma 0.95, 2 to 4 from a warm start, against ~400 sweeps), so it is the faster
        choice for models up to some 10^5 states whose LU stays sparse. Its stopping rule is
        the same two-sided bound on ``T V - V``, checked before every solve, so the result
        carries the same guarantee; ``iterations`` counts the bound checks. ``"auto"``: up to
        ``AUTO_SWEEPS`` (50) value-iteration sweeps, then policy iteration from where they
        stopped: a good warm start converges in the sweeps (CHIRL's later epochs on Taxi need 12
        to 20), a cold start or a large reward step goes on with Newton steps (JctNav's epochs
        would need 150 to 400 sweeps); value iteration only for undiscounted models, above
        200,000 states and where a sparse LU would fill in badly (random graphs; decided
        from the sparsity pattern, ``hmdp.solvers._common.cheap_lu``). ``iterations`` (and the
        callback's count) restart at the switch. Auto's Newton steps reuse their last
        factorization as the Jacobian (chord steps, one triangular solve each) while that
        shrinks ``||T V - V||`` tenfold a step, and refactor otherwise.
    cache : SolverCache, optional
        ``method="auto"``: memory carried between the solves of one model in a sequence (an IRL
        learner's epochs): after an auto solve that needed Newton steps the next skips the
        sweeps, and the chord steps start from the most recent factor (this solve's or the
        occupancy's that followed it: pass the same cache to :func:`occupancy`). It changes
        the cost only, never the guarantee; see :class:`~hmdp.solvers.SolverCache`.

    Warns
    -----
    ValueOverflowWarning
        When the values leave the float64 range: ``converged=False``, ``error_bound=inf``
        (``strict``: :class:`~hmdp.ConvergenceError` instead).

    Returns
    -------
    SoftValueIterationResult
        ``policy`` rows sum to 1 over available actions; at terminal states the policy
        is uniform over the available actions (nothing is taken there).

    Notes
    -----
    Why the stopping rule holds from any start ``V`` (``values0``). Write ``T`` for the soft
    Bellman operator, ``V' = T V``, ``d = V' - V`` and ``m <= d <= M`` on the non-terminal
    states ``N``. ``T`` is convex in ``V`` (log-sum-exp of affine maps) with Jacobian the
    transition matrix ``P_U`` of the soft policy of ``U``, so for any ``U``, ``X``:
    ``P_U (X - U) <= T X - T U <= P_X (X - U)``. With ``X = V*`` (the fixed point) and
    ``U = V``: ``V* - V' = T V* - T V`` lies between ``P_V (V* - V)`` and ``P_* (V* - V)``;
    writing ``V* - V = (V* - V') + d`` and solving the two linear inequalities with the
    non-negative ``(I - P)^{-1} = sum_k P^k`` gives

        sum_{k>=1} P_V^k d  <=  V* - V'  <=  sum_{k>=1} P_*^k d,

    and each sum lies between ``m`` and ``M`` times ``sum_{k>=1} P^k 1_N``, itself between
    ``rho_lo / (1 - rho_lo)`` and ``rho_hi / (1 - rho_hi)`` (:mod:`hmdp.solvers._common`).
    Nothing here involves how ``V`` was reached: the same two-sided bound, hence the same
    guarantee ``||values - V_soft*||_inf <= error_bound``, holds after the first sweep from
    any ``values0``. (The cruder sup-norm form follows too: ``T`` is a ``rho_hi``-contraction
    in the sup norm, ``||V' - V*|| <= rho_hi / (1 - rho_hi) ||d||``.)
    """
    prep = prepare(model)
    tol, max_iter = check_tol(tol, max_iter)
    method = check_choice("method", method, ("value-iteration", "policy-iteration", "auto"))
    cache = check_cache(cache)
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float, np.integer, np.floating)):
        raise ModelTypeError(f"temperature must be a number; got {type(temperature).__name__}")
    temp = float(temperature)
    if not (np.isfinite(temp) and temp > 0):
        raise ModelError(f"temperature must be finite and > 0; got {temperature!r}")
    R, tv = _rewards(prep, rewards)
    S, A, nc = prep.n_states, prep.n_actions, prep.n_chunks
    args = (prep.indptr, prep.indices, prep.weights, R, prep.terminal, tv, prep.available)
    if horizon is not None:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)):
            raise ModelTypeError(f"horizon must be an int or None; got {type(horizon).__name__}")
        if horizon < 1:
            raise ModelError(f"horizon must be >= 1; got {horizon}")
        if method != "value-iteration":
            raise ModelError(
                f"method={method!r} is for the infinite horizon; a finite horizon is one backward pass"
            )
        H = int(horizon)
        V = np.empty((H, S))
        Q = np.empty((H, S, A))
        PI = np.empty((H, S, A))
        if nc == 1:  # small model: all H steps in one serial call (no per-step launch)
            n = S * A
            HK.soft_backward_fh(*args, temp, Q, V, PI, np.empty(n), np.empty(n), np.empty(n, dtype=np.int64))
        else:
            with threads(n_threads):
                nxt = np.zeros(S)  # nothing is collected after the horizon
                for t in range(H - 1, -1, -1):
                    chunked_map(prep, K.soft_step_range, K.soft_step, *args, nxt, temp, Q[t], V[t], PI[t])
                    nxt = V[t]
        finite = not overflowed("soft_value_iteration", V, strict)
        return SoftValueIterationResult(
            values=V,
            q=Q,
            policy=PI,
            iterations=H,
            converged=finite,
            residual=0.0,
            error_bound=0.0,
            temperature=temp,
            horizon=H,
        )

    if values0 is None:
        v = np.where(prep.terminal, tv, 0.0)
    else:
        v = check_vector(values0, S, "values0")
        v[prep.terminal] = tv[prep.terminal]
    auto = method == "auto"
    if auto:
        if (
            prep.rho_hi >= UNDISCOUNTED
            or S > AUTO_MAX_STATES
            or tol <= 0
            or max_iter <= AUTO_SWEEPS
            or not cheap_lu(prep)
        ):
            method = "value-iteration"
        elif cache is not None and cache.newton:
            # the last auto solve on this model needed Newton steps after its sweeps: the sweeps
            # were wasted (50 of them cost 2 to 4 LU solves), so go straight to Newton steps
            method = "policy-iteration"
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                first = soft_value_iteration(
                    model,
                    rewards=rewards,
                    temperature=temp,
                    tol=tol,
                    max_iter=AUTO_SWEEPS,
                    n_threads=n_threads,
                    values0=v,
                    callback=callback,
                )
            if first.converged:
                return first
            if cache is not None:
                cache.newton = True
            v, max_iter, method = np.array(first.values), max_iter - first.iterations, "policy-iteration"
    if method == "policy-iteration":
        with threads(n_threads):
            out_pi = _policy_iteration(prep, args, v, temp, tol, max_iter, strict, callback, auto, cache)
        if cache is not None and out_pi.converged and out_pi.iterations == 1:
            # converged at the first bound check: the start was already at the fixed point, so
            # the next auto solve tries cheap sweeps first again
            cache.newton = False
        return out_pi
    out = np.empty(S)
    q = np.empty((S, A))
    pi = np.empty((S, A))
    undiscounted = prep.rho_hi >= UNDISCOUNTED
    rule = StopRule(prep, tol, temp, _active_abs_max(prep, args[3]))
    steps_est = 1.0
    conv = False
    status = ""
    stalled = 0.0
    bound = raw = np.inf
    shift = 0.0
    dmin = dmax = 0.0
    it = 0
    with threads(n_threads):
        if callback is None and not undiscounted and not use_parallel(prep):
            # small model: all sweeps and the exact-arithmetic stopping test in one compiled call
            # (then the rounded one, and more sweeps if it misses: _common.compiled_to_bound)
            c_lo = prep.rho_lo / (1.0 - prep.rho_lo)
            c_hi = prep.rho_hi / (1.0 - prep.rho_hi)
            it, dmin, dmax, got, status = compiled_to_bound(
                lambda target, n: K.soft_solve(*args, v, out, temp, c_lo, c_hi, target, n), rule, v, max_iter
            )
            if not np.isfinite(dmin):
                bound = raw = 0.0
                conv = tol > 0
            elif got is not None:
                shift, bound, raw = got.shift, got.bound, got.raw
                conv, stalled = status == "met", (got.floor if status == "floor" else 0.0)
        else:
            for it in range(1, max_iter + 1):
                dmin, dmax = chunked(prep, K.soft_range, K.soft_sweep, *args, v, out, temp)
                v, out = out, v
                if not np.isfinite(dmin):
                    bound = raw = 0.0
                    conv = tol > 0
                    if callback is not None:
                        callback(it, 0.0)
                    break
                if not undiscounted:
                    if tol > 0 or callback is not None:
                        b, status = rule.check(dmin, dmax, v)
                        shift, bound, raw = b.shift, b.bound, b.raw
                        stalled = b.floor if status == "floor" else 0.0
                        if callback is not None and not status and b.floor == 0.0:
                            bound = rule.rounded(dmin, dmax, v).bound  # the value shown
                elif tol > 0:
                    res = max(abs(dmin), abs(dmax))
                    if res * steps_est <= tol:
                        # certificate with the current soft policy (lower side; see _common)
                        chunked_map(
                            prep, K.soft_step_range, K.soft_step, *args, out, temp, q, np.empty(S), pi
                        )
                        n_steps = future_steps(prep, pi)
                        steps_est = n_steps if n_steps is not None else 2 * steps_est
                        if n_steps is None:
                            bound = raw = np.inf
                        else:
                            delta = rounding_error(prep, v, res, temp, rule.r_abs)
                            cert, status = settle(certificate(res, n_steps, delta), tol)
                            bound = raw = cert.bound
                            stalled = cert.floor if status == "floor" else 0.0
                if callback is not None:
                    callback(it, float(bound))
                if tol > 0 and bound <= tol:
                    conv = True
                    break
                if status == "floor":
                    break
        if not undiscounted and not conv and np.isfinite(dmin) and it > 0:
            b = rule.rounded(dmin, dmax, v)  # the last sweep's
            shift, bound, raw = b.shift, b.bound, b.raw
        if tol > 0 and shift != 0.0:
            with np.errstate(over="ignore"):  # an overflow is reported by the result, not numpy
                v[~prep.terminal] += shift
        else:
            bound = raw
        vv = np.empty(S)
        chunked_map(prep, K.soft_step_range, K.soft_step, *args, v, temp, q, vv, pi)
    res = max(abs(dmin), abs(dmax)) if np.isfinite(dmin) else 0.0
    if overflowed("soft_value_iteration", v, strict, saturated=not np.isfinite(stalled)):
        conv, bound = False, np.inf
    elif not conv and tol > 0:
        not_converged("soft_value_iteration", it, bound, tol, strict, stalled)
    return SoftValueIterationResult(
        values=v,
        q=q,
        policy=pi,
        iterations=it,
        converged=conv,
        residual=res,
        error_bound=bound,
        temperature=temp,
        horizon=None,
    )


#: ``method="auto"``: value-iteration sweeps before switching to policy iteration (a Newton step
#: costs 10 to 20 sweeps on CHIRL's leaves: one LU, one backup, Python overhead)
AUTO_SWEEPS = 50
#: ... and policy iteration only up to this many states (the LU's fill grows faster beyond)
AUTO_MAX_STATES = 200_000
#: ``method="auto"``: a chord step (an earlier factor as the Jacobian) is taken while the last step
#: shrank the residual at least this much (a refactorization costs some 10 chord steps)
CHORD_RATE = 0.1


def _policy_iteration(
    prep: Prepared,
    args: tuple[np.ndarray, ...],
    v: np.ndarray,
    temp: float,
    tol: float,
    max_iter: int,
    strict: bool,
    callback: Callable[[int, float], object] | None,
    reuse: bool = False,
    cache: SolverCache | None = None,
) -> SoftValueIterationResult:
    """Soft policy iteration (Newton on ``V = T V``) from ``v``; see :func:`soft_value_iteration`.

    Each step: ``T v``, ``Q`` and the soft policy ``pi`` of ``v`` (one soft backup); the
    two-sided bound on ``T v - v`` (the value-iteration stopping rule, valid from any ``v``);
    then ``v <- v + (I - P_pi)^{-1} (T v - v)``, i.e. the exact soft value of ``pi``
    (``(I - P_pi) v' = T v - P_pi v = sum_a pi (r - t log pi)``: reward plus entropy bonus).
    Soft policy iteration improves monotonically, as hard policy iteration does, and is
    Newton's method on the convex map ``T`` (Jacobian ``P_pi``), hence quadratic near the
    fixed point.

    ``reuse`` (``method="auto"``): steps may instead reuse the last factor of some
    ``I - P_pi_old`` (this call's last Newton step, or the ``cache``'s, i.e. an earlier
    solve's or occupancy's) as the Jacobian: a chord step, one triangular solve instead of a
    factorization. A chord step is taken while the previous step shrank ``||T v - v||_inf``
    at least ``CHORD_RATE``-fold (and first, if the cache holds a factor); otherwise the step
    refactors at the current policy, an exact Newton step, from whose result soft policy
    iteration is monotone again. The stopping rule does not depend on how
    ``v`` was reached, so the guarantee is the same.
    """
    S, A = prep.n_states, prep.n_actions
    nonterm = ~prep.terminal
    undiscounted = prep.rho_hi >= UNDISCOUNTED
    q = np.empty((S, A))
    pi = np.empty((S, A))
    tv_ = np.empty(S)
    what = "soft policy iteration: the linear system (I - P_pi) v = T v - P_pi v"
    factor = cache.factor(prep, what) if (reuse and cache is not None) else None
    conv = False
    bound = np.inf
    shift = res = 0.0
    prev_res = np.inf
    steps_est = 1.0
    rule = StopRule(prep, tol, temp, _active_abs_max(prep, args[3]))
    stalled = 0.0
    it = 0
    for it in range(1, max_iter + 1):
        chunked_map(prep, K.soft_step_range, K.soft_step, *args, v, temp, q, tv_, pi)
        d = (tv_ - v)[nonterm]
        if d.size == 0:  # every state terminal: nothing to solve
            v, bound, conv = tv_.copy(), 0.0, tol > 0
            if callback is not None:
                callback(it, 0.0)
            break
        dmin, dmax = float(d.min()), float(d.max())
        res = max(abs(dmin), abs(dmax))
        status = ""
        if not undiscounted:
            b, status = rule.check(dmin, dmax, tv_)
            shift, bound = b.shift, b.bound
            if not status and tol > 0 and b.floor > 0 and 2 * b.floor >= tol and res >= prev_res:
                status = "floor"  # a Newton step that does not shrink T v - v is at float64's floor
        elif tol > 0 and res * steps_est <= tol:
            n_steps = future_steps(prep, pi)  # certificate with the current soft policy (_common)
            steps_est = n_steps if n_steps is not None else 2 * steps_est
            if n_steps is None:
                bound = np.inf
            else:
                b, status = settle(
                    certificate(res, n_steps, rounding_error(prep, tv_, res, temp, rule.r_abs)), tol
                )
                bound = b.bound
        if callback is not None:
            callback(it, float(bound))
        if tol > 0 and bound <= tol:
            conv = True
            v = tv_.copy()
            v[nonterm] += shift
            break
        if status == "floor":
            stalled = b.floor
            v = tv_.copy()
            break
        if factor is None or not res <= CHORD_RATE * prev_res:
            factor = policy_factor(prep, pi, what=what)  # an exact Newton step
            if cache is not None:
                cache.keep(factor)
        v = v + factor.solve(np.where(nonterm, tv_ - v, 0.0))
        prev_res = res
        if not reuse:  # plain soft policy iteration: every step refactors
            factor = None
    vv = np.empty(S)
    chunked_map(prep, K.soft_step_range, K.soft_step, *args, v, temp, q, vv, pi)
    if overflowed("soft_value_iteration", v, strict, saturated=not np.isfinite(stalled)):
        conv, bound = False, np.inf
    elif not conv:  # the bound of the returned (last solved) values, unshifted
        d = (vv - v)[nonterm]
        res = float(np.abs(d).max(initial=0.0))
        if not undiscounted and d.size:
            bound = rule.rounded(float(d.min()), float(d.max()), vv).raw
        if tol > 0:
            not_converged("soft_value_iteration", it, bound, tol, strict, stalled)
    return SoftValueIterationResult(
        values=v,
        q=q,
        policy=pi,
        iterations=it,
        converged=conv,
        residual=res,
        error_bound=float(bound),
        temperature=temp,
        horizon=None,
    )
