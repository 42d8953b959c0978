"""The maximum-entropy IRL step on one leaf (S)MDP, shared by CHIRL and every baseline.

For a state reward ``R`` on a leaf model in weight form ``W`` (``gamma * T`` for a
primitive action, the discounted exit kernel ``E[gamma^N 1{exit = s'}]`` for a macro
action), soft value iteration at temperature 1 gives (Ziebart 2008; seed paper,
appendix)

    Q(s, a) = R(s) + sum_s' W(s, a, s') V(s'),   V(s) = log sum_a exp Q(s, a),
    pi(a | s) = exp(Q(s, a) - V(s)),             V(s) = R(s) at a terminal state.

The demonstrations' negative log-likelihood is ``L_D = - sum_t w_t log pi(a_t | s_t)``
(``w_t = 1`` unless the demonstrations are weighted, e.g. expected counts of inferred
contexts) and its exact gradient is

    dL_D / dR = mu_R - mu_D,
    mu_D(s) = sum_t w_t 1{s_t = s},   nu_D(s) = mu_D(s) - sum_t w_t W(s_t, a_t, s),
    mu_R = nu_D (I - P_pi)^-1,  P_pi(s, s') = sum_a pi(a | s) W(s, a, s'),

``mu_R`` computed by :func:`hmdp.solvers.occupancy` from the signed start ``nu_D``
(the paper's ``Propagate``). This module is numpy only: torch enters in the learner.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from chirl._errors import CHIRLTypeError, ConfigError, DemonstrationError
from hmdp import SMDP, TabularMDP

_SMALL = 50_000  # state-action pairs below which soft VI runs on one thread
_INT64 = np.dtype(np.int64)

__all__ = ["DemoStatistics", "MaxEntStep", "demo_statistics", "maxent_step", "state_reward_model"]


@dataclass(frozen=True, eq=False)
class DemoStatistics:
    """Sufficient statistics of one context's demonstrations on its leaf model."""

    counts: np.ndarray  # [S, A] float64: number of demonstrated pairs (s, a)
    mu: np.ndarray  # [S] float64: mu_D(s), number of demonstrated pairs at s
    nu: np.ndarray  # [S] float64: nu_D(s) = mu_D(s) - sum_t W(s_t, a_t, s) (signed start of Propagate)
    n_pairs: int  # total number of pairs (whatever their weights)
    n_segments: int  # number of demonstration segments
    weight: float | None = None  # sum of the pairs' weights (None: unweighted, every pair counts 1)

    def scaled(self, factor: float) -> DemoStatistics:
        """All counts multiplied by ``factor`` (e.g. ``1 / n_segments`` for per-trajectory averages)."""
        return DemoStatistics(
            self.counts * factor,
            self.mu * factor,
            self.nu * factor,
            self.n_pairs,
            self.n_segments,
            self.weight,
        )


@dataclass(frozen=True, eq=False)
class MaxEntStep:
    """Result of :func:`maxent_step`."""

    nll: float  # L_D = -sum_t log pi(a_t | s_t)
    gradient: np.ndarray  # [S] dL_D/dR = mu_R - mu_D
    mu_R: np.ndarray  # [S] expected visits nu_D (I - P_pi)^-1
    values: np.ndarray  # [S] soft values V
    q: np.ndarray  # [S, A] soft Q (-inf where unavailable)
    policy: np.ndarray  # [S, A] pi(a | s)
    converged: bool  # soft value iteration met its tolerance
    iterations: int  # soft value iteration sweeps


def _as_smdp(model: SMDP | TabularMDP) -> SMDP:
    if isinstance(model, TabularMDP):
        return model.to_smdp()
    if isinstance(model, SMDP):
        return model
    raise CHIRLTypeError(f"model must be an hmdp.SMDP or TabularMDP; got {type(model).__name__}")


def _index_array(x: Any, what: str, k: int) -> np.ndarray:
    """Return segment ``k``'s ``what`` (states or actions) as a 1-D int64 array, or a CHIRLError."""
    if type(x) is np.ndarray and x.dtype is _INT64 and x.ndim == 1:  # the common case: no copy
        return x
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise DemonstrationError(f"segment {k}: {what} must be a 1-D index array; got shape {arr.shape}")
    if arr.size and arr.dtype.kind not in "iu":
        raise CHIRLTypeError(f"segment {k}: {what} must be integer indices; got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


def _pairs(
    states: Sequence[np.ndarray], actions: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the acted states and actions of all segments, concatenated, and each segment's offset.

    Shapes (n,), (n,) and (K,): ``offsets[k]`` is the position of segment ``k``'s first pair.
    """
    if not len(states):
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    st = [_index_array(x, "states", k) for k, x in enumerate(states)]
    ac = [_index_array(x, "actions", k) for k, x in enumerate(actions)]
    ns = np.fromiter(map(len, st), dtype=np.int64, count=len(st))
    na = np.fromiter(map(len, ac), dtype=np.int64, count=len(ac))
    extra = ns - na  # 1: the segment's end state is given, 0: it is not
    bad = (extra != 0) & (extra != 1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DemonstrationError(
            f"segment {k}: {int(ns[k])} states for {int(na[k])} actions (expected {int(na[k])} or "
            f"{int(na[k]) + 1})"
        )
    s = np.concatenate(st)
    if extra.any():  # drop the end states, which have no action
        keep = np.ones(s.shape[0], dtype=bool)
        keep[(np.cumsum(ns) - 1)[extra == 1]] = False
        s = s[keep]
    offsets = np.zeros(na.shape[0], dtype=np.int64)
    np.cumsum(na[:-1], out=offsets[1:])
    return s, np.concatenate(ac), offsets


def _check_pairs(m: SMDP, s: np.ndarray, a: np.ndarray, offsets: np.ndarray) -> None:
    """Refuse pairs the leaf model cannot produce (vectorised); the message names segment and step."""
    S, A = m.n_states, m.n_actions

    def where(j: int) -> str:
        k = int(np.searchsorted(offsets, j, side="right")) - 1
        return f"segment {k}, step {j - int(offsets[k])}"

    bad = (s < 0) | (s >= S)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise DemonstrationError(f"{where(j)}: state {int(s[j])} is outside the leaf model ({S} states)")
    bad = (a < 0) | (a >= A)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise DemonstrationError(
            f"{where(j)}: action {int(a[j])} at state {int(s[j])} is out of range [0, {A})"
        )
    bad = m.terminal[s]
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise DemonstrationError(
            f"{where(j)}: state {int(s[j])} is terminal in the leaf model; no action can be "
            f"demonstrated there (got action {int(a[j])})"
        )
    bad = ~m.available[s, a]
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise DemonstrationError(f"{where(j)}: action {int(a[j])} is not available at state {int(s[j])}")


def demo_statistics(
    model: SMDP | TabularMDP,
    states: Sequence[np.ndarray],
    actions: Sequence[np.ndarray],
    weights: Sequence[np.ndarray | None] | None = None,
) -> DemoStatistics:
    """``mu_D``, ``nu_D`` and pair counts of demonstration segments on a leaf model.

    With ``weights`` every count is a weighted sum: ``counts(s, a) = sum_t w_t 1{s_t = s, a_t = a}``
    (expected counts, e.g. from :func:`chirl.infer_contexts`), and so are ``mu_D`` and ``nu_D``;
    the NLL ``-sum_t w_t log pi(a_t | s_t)`` and its gradient ``mu_R - mu_D`` stay exact, since
    both are linear in the counts.

    Parameters
    ----------
    model : SMDP or TabularMDP
        The leaf model (its weights ``W`` are read).
    states : sequence of int arrays, each shape (n_i + 1,) or (n_i,)
        Leaf-state indices of each segment; only the first ``n_i`` (those with an action) count.
    actions : sequence of int arrays, each shape (n_i,)
        Leaf-action indices.
    weights : sequence of float arrays (n_i,) or None, optional
        Per-pair weights of each segment (finite, >= 0); None, or a None entry: every pair
        weighs 1.

    Returns
    -------
    DemoStatistics

    Raises
    ------
    DemonstrationError
        A pair that the leaf model cannot produce: a state outside ``[0, S)``, an action outside
        ``[0, A)``, a pair at a terminal state (no action is taken there: its value is its reward)
        or an unavailable action; or a segment whose states and actions do not line up. The
        message names the segment and the step.
    CHIRLTypeError
        A segment's states or actions are not integer arrays.
    """
    m = _as_smdp(model)
    S, A = m.n_states, m.n_actions
    if len(states) != len(actions):
        raise ConfigError(f"{len(states)} state sequences for {len(actions)} action sequences")
    if weights is not None and len(weights) != len(actions):
        raise ConfigError(f"{len(weights)} weight sequences for {len(actions)} action sequences")
    s, a, offsets = _pairs(states, actions)
    _check_pairs(m, s, a, offsets)
    w: np.ndarray | None = None
    if weights is not None and any(x is not None for x in weights):
        parts = []
        for k, (x, acts) in enumerate(zip(weights, actions, strict=True)):
            n = len(acts)
            arr = np.ones(n) if x is None else np.asarray(x, dtype=np.float64)
            if arr.shape != (n,) or not np.all(np.isfinite(arr)) or (arr < 0).any():
                raise ConfigError(
                    f"weights of segment {k} must be {n} finite numbers >= 0; got {np.asarray(x)!r}"
                )
            parts.append(arr)
        w = np.concatenate(parts) if parts else np.zeros(0)
    counts = np.bincount(s * A + a, weights=w, minlength=S * A).astype(np.float64)
    mu = counts.reshape(S, A).sum(axis=1)
    nu = mu - m.weight_matrix().T @ counts
    return DemoStatistics(
        counts.reshape(S, A),
        mu,
        np.asarray(nu, dtype=np.float64),
        int(s.size),
        len(states),
        None if w is None else float(w.sum()),
    )


def state_reward_model(model: SMDP | TabularMDP, rewards: np.ndarray) -> SMDP:
    """Return the leaf model with a state reward: ``R(s, a) = r(s)`` and terminal values ``r(s)``."""
    m = _as_smdp(model)
    r = np.ascontiguousarray(rewards, dtype=np.float64)
    if r.shape != (m.n_states,):
        raise ConfigError(f"rewards must have shape ({m.n_states},); got {r.shape}")
    # SMDP.replace shares the unchanged (read-only) arrays rather than copying the whole model
    return m.replace(
        rewards=np.ascontiguousarray(np.where(m.available, r[:, None], 0.0)),
        terminal_values=np.where(m.terminal, r, 0.0),
    )


def maxent_step(
    model: SMDP | TabularMDP,
    rewards: np.ndarray,
    stats: DemoStatistics,
    *,
    tol: float = 1e-8,
    max_iter: int = 100_000,
    values0: np.ndarray | None = None,
    cache: Any = None,
    **solver_options: Any,
) -> MaxEntStep:
    """One MaxEnt IRL evaluation: soft VI, occupancy from ``nu_D``, NLL and its gradient.

    Parameters
    ----------
    model : SMDP or TabularMDP
        Leaf model; its own rewards are ignored.
    rewards : float array, shape (S,)
        The state reward ``R``.
    stats : DemoStatistics
        From :func:`demo_statistics` on the same model.
    tol, max_iter
        Passed to :func:`hmdp.solvers.soft_value_iteration`.
    values0 : float array, shape (S,), optional
        Warm start of the soft solve (the previous epoch's values); the result is the same
        fixed point to ``tol``.
    cache : hmdp.solvers.SolverCache, optional
        Memory of this context's earlier steps on the same model (one cache per context):
        the soft solve's switch to Newton steps and the occupancy's factorization, reused as
        the next soft solve's Jacobian. Changes the cost only; the same fixed point to ``tol``.
    **solver_options
        Further keyword arguments of :func:`hmdp.solvers.soft_value_iteration`; ``n_threads``
        defaults to 1 on models with fewer than 50,000 state-action pairs, ``method`` to
        ``"auto"`` (soft policy iteration when value iteration would need more than 50 sweeps
        from the warm start; the same fixed point and guarantee either way).

    Returns
    -------
    MaxEntStep
    """
    from hmdp.solvers import occupancy, soft_value_iteration

    m = _as_smdp(model)
    r = np.ascontiguousarray(rewards, dtype=np.float64)
    if r.shape != (m.n_states,):
        raise ConfigError(f"rewards must have shape ({m.n_states},); got {r.shape}")
    if not np.all(np.isfinite(r)):
        s = int(np.flatnonzero(~np.isfinite(r))[0])
        raise ConfigError(f"reward of leaf state {s} is {float(r[s])!r}")
    if "n_threads" not in solver_options and m.n_states * m.n_actions < _SMALL:
        solver_options = {**solver_options, "n_threads": 1}  # thread start-up dominates small sweeps
    if values0 is not None:
        solver_options = {**solver_options, "values0": values0}
    if "method" not in solver_options:
        # soft policy iteration (a few sparse LU solves) when the warm start is far from the fixed
        # point, sweeps when it is near: see hmdp.solvers.soft_value_iteration's method="auto"
        solver_options = {**solver_options, "method": "auto"}
    if cache is not None and solver_options["method"] == "auto":
        solver_options = {**solver_options, "cache": cache}
    soft = soft_value_iteration(m, rewards=r, tol=tol, max_iter=max_iter, **solver_options)
    policy = np.asarray(soft.policy, dtype=np.float64)
    q = np.asarray(soft.q, dtype=np.float64)
    v = np.asarray(soft.values, dtype=np.float64)
    mask = stats.counts > 0
    logp = q[mask] - v[np.nonzero(mask)[0]]
    nll = float(-(stats.counts[mask] * logp).sum())
    # exact (one sparse LU) unless the leaf's LU would fill in, then the iterative tail-bounded sum
    mu_r = np.asarray(occupancy(m, policy, stats.nu, method="auto", tol=1e-10, cache=cache), dtype=np.float64)
    return MaxEntStep(
        nll=nll,
        gradient=mu_r - stats.mu,
        mu_R=mu_r,
        values=v,
        q=q,
        policy=policy,
        converged=bool(getattr(soft, "converged", True)),
        iterations=int(getattr(soft, "iterations", 0)),
    )
