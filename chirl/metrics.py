"""Evaluation metrics: expected value difference, negative log-likelihood, modified Hausdorff distance.

EVD (seed paper, section 4.2; Levine et al. 2011):
``EVD = sum_s nu0(s) [V*(s) - V^{pi_R}(s)]`` under the true reward ``R*``, where ``pi_R``
is optimal for the learned reward and values are exact (policy evaluation, no Monte
Carlo). It is reported raw (task reward units), normalised by ``|R*|_1`` (the paper's
``c |R*|_1 = 1``: ``sum_s |R*(s)|`` for a state reward, ``sum_{s,a} |R*(s, a)|`` over the available
pairs of non-terminal states for a state-action reward), and as a fraction of the EVD of the
uniform random policy over the available actions (scale-free, any reward).

NLL: ``-sum_t log pi_R(a_t | s_t)`` with ``pi_R`` the soft-optimal (MaxEnt) policy of the
learned reward.

MHD (Dubuisson & Jain 1994; used for IRL by Wulfmeier et al. 2017):
``d(A, B) = mean_{a in A} min_{b in B} |a - b|``, ``MHD(A, B) = max(d(A, B), d(B, A))``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from chirl._errors import ConfigError
from chirl._maxent import DemoStatistics, _as_smdp, demo_statistics, state_reward_model
from chirl._problems import LeafProblem
from hmdp import SMDP, TabularMDP

__all__ = ["EVD", "evd", "hierarchical_evd", "leaf_evd", "mhd", "nll", "random_policy"]


@dataclass(frozen=True)
class EVD:
    """Expected value difference of a policy under the true reward, in three normalisations."""

    raw: float  # sum_s nu0(s) [V*(s) - V^pi(s)], task reward units
    normalized: float  # raw / |R*|_1: sum_s |R*(s)|, or sum |R*(s, a)| over available non-terminal pairs
    random: float  # raw EVD of the uniform random policy
    fraction: float  # raw / random (scale-free); NaN when random == 0
    optimal_value: float  # sum_s nu0(s) V*(s)
    policy_value: float  # sum_s nu0(s) V^pi(s)


def random_policy(model: SMDP | TabularMDP) -> np.ndarray:
    """Return the uniform policy over available actions, shape (S, A) (terminal rows uniform too)."""
    m = _as_smdp(model)
    avail = m.available.astype(np.float64)
    avail[avail.sum(axis=1) == 0] = 1.0
    return avail / avail.sum(axis=1, keepdims=True)


def _true_model(model: SMDP | TabularMDP, true_reward: np.ndarray) -> tuple[SMDP, bool]:
    m = _as_smdp(model)
    r = np.asarray(true_reward, dtype=np.float64)
    if r.shape == (m.n_states,):
        return state_reward_model(m, r), True
    if r.shape == (m.n_states, m.n_actions):
        return m.replace(rewards=np.ascontiguousarray(np.where(m.available, r, 0.0))), False
    raise ConfigError(
        f"true_reward must have shape ({m.n_states},) or ({m.n_states}, {m.n_actions}); got {r.shape}"
    )


def evd(
    model: SMDP | TabularMDP,
    true_reward: np.ndarray | None = None,
    *,
    policy: np.ndarray | None = None,
    learned_reward: np.ndarray | None = None,
    values: np.ndarray | None = None,
    initial: np.ndarray | None = None,
    tol: float = 1e-10,
) -> EVD:
    """Compute the expected value difference of a policy under the true reward (exact).

    Parameters
    ----------
    model : TabularMDP or SMDP
        The model the policy acts on (a flat task or a leaf model).
    true_reward : float array, shape (S,) or (S, A), optional
        The true reward: a state reward received in ``s`` (terminal value ``R*(s)``), or a
        state-action reward. Default: the model's own rewards ``(S, A)``.
    policy : array, shape (S,) int or (S, A) probabilities, optional
        The evaluated policy.
    learned_reward : float array, shape (S,), optional
        A learned state reward; its greedy optimal policy is evaluated.
    values : float array, shape (S,), optional
        ``V^pi`` computed elsewhere (a hierarchical policy executed by call and return, evaluated
        exactly by :mod:`hmdp.execution`), under the same true reward.
    initial : float array, shape (S,), optional
        ``nu0``; default ``mdp.initial`` for a TabularMDP, else uniform over non-terminal states.
    tol : float
        Value-iteration tolerance for ``V*``.

    Returns
    -------
    EVD
    """
    from hmdp.solvers import policy_evaluation, value_iteration

    if sum(x is not None for x in (policy, learned_reward, values)) != 1:
        raise ConfigError("give exactly one of policy=, learned_reward=, values=")
    m = _as_smdp(model)
    if true_reward is None:
        true_m, is_state = m, False
        state_r = None
    else:
        true_m, is_state = _true_model(m, true_reward)
        state_r = np.asarray(true_reward, dtype=np.float64) if is_state else None
    if initial is None:
        if isinstance(model, TabularMDP):
            nu0 = model.initial
        else:
            nu0 = (~m.terminal).astype(np.float64)
            nu0 = nu0 / nu0.sum()
    else:
        nu0 = np.asarray(initial, dtype=np.float64)
        if nu0.shape != (m.n_states,):
            raise ConfigError(f"initial must have shape ({m.n_states},); got {nu0.shape}")
    nt = 1 if m.n_states * m.n_actions < 50_000 else None  # thread start-up dominates small sweeps
    v_star = np.asarray(value_iteration(true_m, tol=tol, n_threads=nt).values)
    if values is not None:
        v_pi = np.asarray(values, dtype=np.float64)
        if v_pi.shape != (m.n_states,):
            raise ConfigError(f"values must have shape ({m.n_states},); got {v_pi.shape}")
        if not np.all(np.isfinite(v_pi[nu0 > 0])):
            s = int(np.flatnonzero((nu0 > 0) & ~np.isfinite(v_pi))[0])
            raise ConfigError(f"values is {v_pi[s]!r} at start state {s}")
        v_pi = np.where(nu0 > 0, v_pi, 0.0)
    else:
        if learned_reward is not None:
            learned_m = state_reward_model(m, learned_reward)
            policy = np.asarray(value_iteration(learned_m, tol=tol, n_threads=nt).policy)
        assert policy is not None  # exactly one of the three was given (checked above)
        v_pi = np.asarray(policy_evaluation(true_m, policy, n_threads=nt))
    v_rand = np.asarray(policy_evaluation(true_m, random_policy(m), n_threads=nt))
    opt = float(nu0 @ v_star)
    raw = opt - float(nu0 @ v_pi)
    rand = opt - float(nu0 @ v_rand)
    # the paper's c |R*|_1 = 1: over states for a state reward, over the available pairs of the
    # non-terminal states for a state-action reward (terminal rows are never acted in)
    if state_r is not None:
        l1 = float(np.abs(state_r).sum())
    else:
        pairs = true_m.available & ~true_m.terminal[:, None]
        l1 = float(np.abs(true_m.rewards[pairs]).sum())
    norm = raw / l1 if l1 > 0 else float("nan")
    frac = raw / rand if rand > 0 else float("nan")
    return EVD(
        raw=raw, normalized=norm, random=rand, fraction=frac, optimal_value=opt, policy_value=opt - raw
    )


def leaf_evd(problem: LeafProblem, learned_reward: np.ndarray, *, tol: float = 1e-10) -> EVD:
    """EVD of a context on its own leaf model, under ``problem.true_reward`` from its start distribution."""
    if problem.true_reward is None:
        raise ConfigError(f"context {problem.context.label!r} has no true reward")
    return evd(
        problem.model,
        problem.true_reward,
        learned_reward=learned_reward,
        initial=problem.start_distribution(),
        tol=tol,
    )


def hierarchical_evd(graph: Any, policy: Any) -> EVD:
    """EVD of a hierarchical policy executed by call and return on the flat task (exact).

    The true reward is ``graph.mdp``'s own reward (what the executor pays): ``V*`` is the flat
    optimum, ``V^pi`` the exact value of call-and-return execution (:func:`hmdp.execution.evaluate`),
    ``nu0 = mdp.initial``, and the random baseline is the uniform policy over primitive actions.
    """
    from hmdp.execution import evaluate

    mdp = graph.mdp
    ev = evaluate(graph, policy, start=mdp.initial)
    return evd(mdp, values=np.asarray(ev.values), initial=mdp.initial)


def nll(
    model: SMDP | TabularMDP,
    rewards: np.ndarray,
    demonstrations: DemoStatistics | tuple[Sequence[np.ndarray], Sequence[np.ndarray]],
    *,
    tol: float = 1e-10,
) -> float:
    """Negative log-likelihood ``-sum_t log pi_R(a_t | s_t)`` of demonstrations under a state reward.

    Parameters
    ----------
    model : TabularMDP or SMDP
    rewards : float array, shape (S,)
        The (learned) state reward.
    demonstrations : DemoStatistics or (states, actions)
        Pair counts, or leaf-state and leaf-action index sequences per segment.
    """
    from hmdp.solvers import soft_value_iteration

    stats = (
        demonstrations
        if isinstance(demonstrations, DemoStatistics)
        else demo_statistics(model, demonstrations[0], demonstrations[1])
    )
    soft = soft_value_iteration(_as_smdp(model), rewards=np.asarray(rewards, dtype=np.float64), tol=tol)
    q = np.asarray(soft.q)
    v = np.asarray(soft.values)
    mask = stats.counts > 0
    return float(-(stats.counts[mask] * (q[mask] - v[np.nonzero(mask)[0]])).sum())


def _as_points(x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] == 0:
        raise ConfigError(f"a trajectory must be a non-empty (n, k) array of points; got shape {a.shape}")
    return a


def _mhd_points(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial.distance import cdist

    d = cdist(a, b)
    return float(max(d.min(axis=1).mean(), d.min(axis=0).mean()))


def mhd(a: Any, b: Any, *, paired: bool | None = None) -> float:
    """Compute the modified Hausdorff distance between two trajectories or two sets of trajectories.

    Parameters
    ----------
    a, b : array (n, k) / (m, k), or sequences of such arrays
        Points of a trajectory (grid positions, say), or a set of trajectories.
    paired : bool, optional
        For sets: ``True`` averages the MHD of ``a[i]`` and ``b[i]`` (equal-length sets: the
        demonstrated and the policy's trajectory from the same start); ``False`` pools each set's
        points into one point set. Default: paired when the sets have equal length.

    Returns
    -------
    float
        ``max(mean_a min_b |a - b|, mean_b min_a |a - b|)`` (Euclidean), or its mean over pairs.
    """
    is_set_a = isinstance(a, (list, tuple)) and len(a) > 0 and np.ndim(a[0]) >= 1 and not np.isscalar(a[0])
    is_set_b = isinstance(b, (list, tuple)) and len(b) > 0 and np.ndim(b[0]) >= 1 and not np.isscalar(b[0])
    if is_set_a != is_set_b:
        raise ConfigError("mhd: give two trajectories or two sets of trajectories")
    if not is_set_a:
        return _mhd_points(_as_points(a), _as_points(b))
    A = [_as_points(x) for x in a]
    B = [_as_points(x) for x in b]
    if paired is None:
        paired = len(A) == len(B)
    if paired:
        if len(A) != len(B):
            raise ConfigError(f"mhd(paired=True) needs sets of equal size; got {len(A)} and {len(B)}")
        return float(np.mean([_mhd_points(x, y) for x, y in zip(A, B, strict=True)]))
    return _mhd_points(np.concatenate(A), np.concatenate(B))
