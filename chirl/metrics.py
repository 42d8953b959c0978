"""Evaluation metrics: expected value difference, negative log-likelihood, modified Hausdorff distance.

EVD (seed paper, section 4.2; Levine et al. 2011):
``EVD = sum_s nu0(s) [V*(s) - V^{pi_R}(s)]`` under the true reward ``R*``, where ``pi_R``
is optimal for the learned reward (ties split evenly, as :func:`chirl.plan` and :mod:`chirl.tasks`
plan it) and values are exact (policy evaluation, no Monte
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

from chirl._checks import check_tol
from chirl._errors import CHIRLTypeError, ConfigError
from chirl._maxent import DemoStatistics, _as_smdp, demo_statistics, state_reward_model
from chirl._planning import optimal_policy
from chirl._problems import LeafProblem
from hmdp import SMDP, ModelError, TabularMDP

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


def _float_array(x: Any, name: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Return ``x`` as a float64 array of ``shape`` (not checked finite), or a CHIRLError naming ``name``."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise CHIRLTypeError(f"{where}{name} must be a float array of shape {shape}; got {x!r}") from None
    if arr.shape != shape:
        raise ConfigError(f"{where}{name} must have shape {shape}; got {arr.shape}")
    return arr


def _check_finite(arr: np.ndarray, name: str, where: str, mask: np.ndarray | None = None) -> None:
    """Refuse NaN or infinite entries of ``arr`` (where ``mask``), naming the first one's state."""
    bad = ~np.isfinite(arr) if mask is None else mask & ~np.isfinite(arr)
    if bad.any():
        idx = np.unravel_index(int(np.flatnonzero(bad)[0]), arr.shape)
        at = f"state {int(idx[0])}" + (f", action {int(idx[1])}" if arr.ndim == 2 else "")
        raise ConfigError(f"{where}{name} is {float(arr[idx])!r} at {at}")


def _start_distribution(initial: Any, m: SMDP, where: str) -> np.ndarray:
    """Return ``initial`` checked as a distribution over the model's states, (S,)."""
    nu0 = _float_array(initial, "initial", (m.n_states,), where)
    _check_finite(nu0, "initial", where)
    if (nu0 < 0).any():
        s = int(np.flatnonzero(nu0 < 0)[0])
        raise ConfigError(f"{where}initial must be a distribution; got weight {float(nu0[s])!r} at state {s}")
    total = float(nu0.sum())
    if abs(total - 1.0) > 1e-8:
        raise ConfigError(f"{where}initial must be a distribution (sum 1); its weights sum to {total!r}")
    return nu0


def _true_model(model: SMDP | TabularMDP, true_reward: np.ndarray, where: str = "") -> tuple[SMDP, bool]:
    m = _as_smdp(model)
    try:
        r = np.asarray(true_reward, dtype=np.float64)
    except (TypeError, ValueError):
        raise CHIRLTypeError(f"{where}true_reward must be a float array; got {true_reward!r}") from None
    if r.shape == (m.n_states,):
        _check_finite(r, "true_reward", where)
        return state_reward_model(m, r), True
    if r.shape == (m.n_states, m.n_actions):
        _check_finite(r, "true_reward", where, mask=np.asarray(m.available, dtype=bool))
        return m.replace(rewards=np.ascontiguousarray(np.where(m.available, r, 0.0))), False
    raise ConfigError(
        f"{where}true_reward must have shape ({m.n_states},) or ({m.n_states}, {m.n_actions}); got {r.shape}"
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
        state-action reward (read at the available pairs). Default: the model's own rewards ``(S, A)``.
    policy : array, shape (S,) int or (S, A) probabilities, optional
        The evaluated policy.
    learned_reward : float array, shape (S,), optional
        A learned state reward; its optimal policy is evaluated, ties split evenly
        (:func:`chirl._planning.optimal_policy`, as :func:`chirl.plan` and :mod:`chirl.tasks`
        plan a learned reward: a constant reward gives the uniform policy).
    values : float array, shape (S,), optional
        ``V^pi`` computed elsewhere (a hierarchical policy executed by call and return, evaluated
        exactly by :mod:`hmdp.execution`), under the same true reward.
    initial : float array, shape (S,), optional
        ``nu0``, a distribution over states (weights >= 0 summing to 1); default ``mdp.initial``
        for a TabularMDP, else uniform over non-terminal states.
    tol : float
        Value-iteration tolerance for ``V*`` (and for the learned reward's optimal policy).

    Returns
    -------
    EVD

    Raises
    ------
    ConfigError
        Not exactly one of ``policy``, ``learned_reward``, ``values``; an array of the wrong shape;
        a NaN or infinite reward (named, with its state); an invalid policy; ``initial`` not a
        distribution.
    """
    return _evd(
        model,
        true_reward,
        policy=policy,
        learned_reward=learned_reward,
        values=values,
        initial=initial,
        tol=tol,
        where="",
    )


def _evd(
    model: SMDP | TabularMDP,
    true_reward: np.ndarray | None,
    *,
    policy: np.ndarray | None,
    learned_reward: np.ndarray | None,
    values: np.ndarray | None,
    initial: np.ndarray | None,
    tol: float,
    where: str,
) -> EVD:
    """:func:`evd`; ``where`` prefixes every error message (``"context 'x': "``)."""
    from hmdp.solvers import policy_evaluation, value_iteration

    if sum(x is not None for x in (policy, learned_reward, values)) != 1:
        raise ConfigError(f"{where}give exactly one of policy=, learned_reward=, values=")
    tol = check_tol(tol)
    m = _as_smdp(model)
    if true_reward is None:
        true_m, is_state = m, False
        state_r = None
    else:
        true_m, is_state = _true_model(m, true_reward, where)
        state_r = np.asarray(true_reward, dtype=np.float64) if is_state else None
    if initial is None:
        if isinstance(model, TabularMDP):
            nu0 = model.initial
        else:
            nu0 = (~m.terminal).astype(np.float64)
            nu0 = nu0 / nu0.sum()
    else:
        nu0 = _start_distribution(initial, m, where)
    nt = 1 if m.n_states * m.n_actions < 50_000 else None  # thread start-up dominates small sweeps
    v_star = np.asarray(value_iteration(true_m, tol=tol, n_threads=nt).values)
    if values is not None:
        v_pi = _float_array(values, "values", (m.n_states,), where)
        if not np.all(np.isfinite(v_pi[nu0 > 0])):
            s = int(np.flatnonzero((nu0 > 0) & ~np.isfinite(v_pi))[0])
            raise ConfigError(f"{where}values is {float(v_pi[s])!r} at start state {s}")
        v_pi = np.where(nu0 > 0, v_pi, 0.0)
    else:
        if learned_reward is not None:
            learned = _float_array(learned_reward, "learned_reward", (m.n_states,), where)
            _check_finite(learned, "learned_reward", where)
            policy = optimal_policy(m, learned, tol=tol)
        assert policy is not None  # exactly one of the three was given (checked above)
        try:
            v_pi = np.asarray(policy_evaluation(true_m, policy, n_threads=nt))
        except ModelError as exc:  # the model and rewards are checked: the policy is at fault
            raise ConfigError(f"{where}policy: {exc}") from None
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
    """EVD of a context on its own leaf model, under ``problem.true_reward`` from its start distribution.

    Parameters
    ----------
    problem : LeafProblem
        The context's leaf problem; needs a ``true_reward``.
    learned_reward : float array, shape (S,)
        The learned state reward on the leaf states; its optimal policy (ties split evenly) is
        evaluated, as by ``evd(learned_reward=)``.
    tol : float
        Value-iteration tolerance.

    Returns
    -------
    EVD
        From ``problem.start_distribution()``.

    Raises
    ------
    ConfigError
        As :func:`evd`, the message naming the context.
    """
    if not isinstance(problem, LeafProblem):
        raise CHIRLTypeError(f"problem must be a chirl.LeafProblem; got {type(problem).__name__}")
    where = f"context {problem.context.label!r}: "
    if problem.true_reward is None:
        raise ConfigError(f"{where}no true reward")
    return _evd(
        problem.model,
        problem.true_reward,
        policy=None,
        learned_reward=learned_reward,
        values=None,
        initial=problem.start_distribution(),
        tol=tol,
        where=where,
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
        Pair counts, or leaf-state and leaf-action index sequences per segment (checked by
        :func:`chirl._maxent.demo_statistics`: every pair must be one the model can produce, at
        a non-terminal state).
    tol : float
        Soft value-iteration tolerance.

    Returns
    -------
    float
    """
    from hmdp.solvers import soft_value_iteration

    m = _as_smdp(model)
    tol = check_tol(tol)
    r = _float_array(rewards, "rewards", (m.n_states,), "")
    _check_finite(r, "rewards", "")
    if isinstance(demonstrations, DemoStatistics):
        stats = demonstrations
        if stats.counts.shape != (m.n_states, m.n_actions):
            raise ConfigError(
                f"demonstrations: statistics of shape {stats.counts.shape} for a model of "
                f"{(m.n_states, m.n_actions)} state-action pairs"
            )
    elif isinstance(demonstrations, (tuple, list)) and len(demonstrations) == 2:
        stats = demo_statistics(m, demonstrations[0], demonstrations[1])
    else:
        raise CHIRLTypeError(
            "demonstrations must be DemoStatistics or a (states, actions) pair of sequences; got "
            f"{type(demonstrations).__name__}"
        )
    soft = soft_value_iteration(m, rewards=r, tol=tol)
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
