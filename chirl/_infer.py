"""The posterior over the contexts of unlabelled demonstrations (the E-step of :mod:`chirl._em`).

CHIRL learns from demonstrations whose every step carries its context. Recorded data usually
has states and actions only. Given the current leaf rewards, and so a soft policy per context,
:func:`infer_contexts` computes for every step the posterior over the latent context, exactly, by
a forward-backward pass in log space. Two models are covered.

**Contexts fixed for an episode** (a :class:`~chirl.ContextHierarchy` as the first argument:
GoalNav's destination, JctNav's rule and intention). The latent is one context ``k`` per
trajectory, drawn from a prior ``p(k)`` (uniform by default), and

    p(k | s, a) ∝ p(k) prod_t pi_k(a_t | s_t),

the chain with no returns. Cost per trajectory: ``O(T K)`` for ``K`` contexts after the policy
look-ups.

**MAXQ call stacks** (a :class:`hmdp.taskgraph.TaskGraph`: Taxi). The latent of step ``t`` is
the call stack ``z_t`` under which the primitive ``a_t`` was executed (root first, ending with
its caller), and the model is the executor's call-and-return semantics
(:mod:`hmdp.execution._execute`):

- before step ``t`` the *decision stack* ``d_t`` is what is left of ``z_{t-1}`` after the
  returns at ``s_t``: the frames of ``z_{t-1}`` are checked root first and the stack is cut
  before the highest frame whose subtask is terminal at ``s_t`` (``d_0 = (root,)``); a cut at
  the root ends the episode, so a trajectory that goes on past it has probability 0;
- from ``d_t`` the frames push children down to ``z_t``, each choice drawn from the caller's
  soft policy over its children (macro actions and primitives) at ``s_t``; a subtask child can
  be pushed only where it is not terminal;
- ``a_t`` is drawn from the soft policy of ``z_t``'s last frame; the transition to ``s_{t+1}``
  is the MDP's and does not depend on the stack, so it cancels and is left out.

So ``p(z_t | z_{t-1}, s_t) pi(a_t | z_t, s_t) = E_t[cut(z_{t-1}, s_t), z_t]`` with
``E_t[d, z] = prod_{frames f of z below d} pi_f(child | s_t) * pi_z(a_t | s_t)``: a Markov chain
over the stacks, given the observed states, whose forward-backward pass is exact. Its value is
the likelihood of the actions given the states, ``log p(a_{0:T} | s_{0:T})`` (the dynamics
factor, the same for every stack, left out). Consecutive steps whose stacks agree down to a
frame are one call of that frame (a frame that returns is terminal where it returned, so it
cannot be called again at once): the stack sequence fixes the call structure. The expected
decision counts ``E[#{t : frame f chose c at s_t}]`` come from the pairwise marginals
``xi_t(z_{t-1}, z_t)``; :meth:`ContextPosterior.demonstrations` turns them into weighted
:class:`~chirl.Demonstrations` (the paper's macro pairs, with expected counts).

A frame whose call path is a context takes its soft policy from that context's leaf problem
(``state_map`` places a flat state in the leaf; a state outside the leaf or terminal in it has
probability 0); a frame that is not a context (Taxi's dummy root) chooses uniformly among its
callable children (Taxi: exactly one of Get and Put is callable at any state, so the root's
choice is determined). A primitive child that the MDP does not allow at ``s_t`` is not callable.
Cost per trajectory of length ``T``: ``O(T (|D| |Z| h + |Z|^2))`` for ``|Z|`` stacks that call
primitives, ``|D|`` call paths and depth ``h`` (Taxi: ``|Z| = 10``, ``|D| = 11``, ``h = 3``),
plus the ``O(T |D|)`` policy look-ups; one soft value iteration per context computes the policies
(:func:`soft_log_policies`, the cost of one CHIRL epoch's solves).

Every probability is kept as a logarithm (``log pi = Q - V`` from soft value iteration, never
``log`` of an underflowed ``exp``), so long trajectories and sharp policies lose nothing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from chirl._demos import Demonstrations, Segment
from chirl._errors import CHIRLTypeError, ConfigError, DemonstrationError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._maxent import _as_smdp
from chirl._problems import LeafProblem, problems_by_context

__all__ = ["ContextPosterior", "infer_contexts", "soft_log_policies", "uniform_log_policies"]

_NEG = -np.inf


@dataclass(frozen=True, eq=False)
class ContextPosterior:
    """Result of :func:`infer_contexts`: the posterior over every step's latent context.

    The latent values are call stacks (task graphs) or contexts (contexts fixed for an episode);
    each has the context label of its deepest frame, the label a labelled step would carry.
    """

    hierarchy: ContextHierarchy  # the contexts the labels name
    latent: tuple[Any, ...]  # [Z] latent values: call stacks (tuples of subtask names) or Contexts
    labels: tuple[str, ...]  # [Z] context label of each latent value
    marginals: tuple[np.ndarray, ...]  # [n] (T_i, Z) float64: p(z_t = z | s, a) per step
    log_likelihood: np.ndarray  # [n] float64: log p(a_{0:T} | s_{0:T}) per trajectory
    states: tuple[np.ndarray, ...]  # [n] (T_i + 1,) int64 flat states
    counts: tuple[dict[Context, np.ndarray], ...]  # [n] context -> (T_i, A_kappa) expected decisions
    problems: dict[Context, LeafProblem]  # the leaf problems whose actions index `counts`
    primitive: dict[Context, np.ndarray]  # context -> [A_kappa] bool: leaf action is a primitive

    @property
    def total_log_likelihood(self) -> float:
        """Sum of the per-trajectory log-likelihoods."""
        return float(self.log_likelihood.sum())

    def __len__(self) -> int:
        return len(self.marginals)

    def label_marginals(self, i: int) -> tuple[tuple[str, ...], np.ndarray]:
        """Posterior of trajectory ``i``'s step labels: (labels (L,), probabilities (T_i, L))."""
        names = tuple(dict.fromkeys(self.labels))
        col = {n: j for j, n in enumerate(names)}
        out = np.zeros((self.marginals[i].shape[0], len(names)))
        for z, lab in enumerate(self.labels):
            out[:, col[lab]] += self.marginals[i][:, z]
        return names, out

    def map_labels(self) -> list[tuple[str, ...]]:
        """Return the most probable label of every step (marginally, per step), one tuple per trajectory."""
        out = []
        for i in range(len(self)):
            names, p = self.label_marginals(i)
            out.append(tuple(names[j] for j in p.argmax(axis=1)))
        return out

    def accuracy(self, labels: Sequence[Sequence[str]]) -> float:
        """Fraction of steps whose most probable label equals the given (hidden, true) label."""
        if len(labels) != len(self):
            raise ConfigError(f"{len(labels)} label sequences for {len(self)} trajectories")
        hit = total = 0
        for i, (guess, true) in enumerate(zip(self.map_labels(), labels, strict=True)):
            true = [self.hierarchy.context(x).label for x in true]
            if len(true) != len(guess):
                raise ConfigError(f"trajectory {i}: {len(true)} labels for {len(guess)} steps")
            hit += sum(g == t for g, t in zip(guess, true, strict=True))
            total += len(guess)
        return hit / total if total else math.nan

    def confusion(
        self, labels: Sequence[Sequence[str]], trajectories: Sequence[int] | None = None
    ) -> tuple[tuple[str, ...], np.ndarray]:
        """Count (true label, most probable label) pairs over the steps of some trajectories.

        Parameters
        ----------
        labels : sequence of label sequences
            The hidden true labels of every trajectory.
        trajectories : sequence of int, optional
            Which trajectories to count (default all).

        Returns
        -------
        names : tuple of str, shape (L,)
            Every label of the latent values, then any other true label met.
        counts : int array, shape (L, L)
            ``counts[i, j]``: steps with true label ``names[i]`` guessed as ``names[j]``.
        """
        if len(labels) != len(self):
            raise ConfigError(f"{len(labels)} label sequences for {len(self)} trajectories")
        guesses = self.map_labels()
        names = list(dict.fromkeys(self.labels))
        pairs: list[tuple[str, str]] = []
        for i in range(len(self)) if trajectories is None else trajectories:
            true = [self.hierarchy.context(x).label for x in labels[i]]
            if len(true) != len(guesses[i]):
                raise ConfigError(f"trajectory {i}: {len(true)} labels for {len(guesses[i])} steps")
            pairs.extend(zip(true, guesses[i], strict=True))
        names.extend(t for t in dict.fromkeys(t for t, _ in pairs) if t not in names)
        col = {n: j for j, n in enumerate(names)}
        counts = np.zeros((len(names), len(names)), dtype=np.int64)
        for t, g in pairs:
            counts[col[t], col[g]] += 1
        return tuple(names), counts

    def renamed_accuracy(
        self, labels: Sequence[Sequence[str]], trajectories: Sequence[int] | None = None
    ) -> float:
        """Label accuracy after the best one-to-one renaming of the guessed labels.

        What EM can reach where contexts are exchangeable (they share one model): the guessed
        labels are matched to the true ones by an optimal assignment on :meth:`confusion`.
        """
        from scipy.optimize import linear_sum_assignment

        _, counts = self.confusion(labels, trajectories)
        total = int(counts.sum())
        if total == 0:
            return math.nan
        rows, cols = linear_sum_assignment(counts, maximize=True)
        return float(counts[rows, cols].sum()) / total

    def demonstrations(self, *, min_weight: float = 1e-12) -> Demonstrations:
        """Return the expected decision counts as weighted :class:`~chirl.Demonstrations` on the leaves.

        Each pair ``(x, a)`` of a context at step ``t`` weighs ``E[#{frame of that context chose a
        at s_t}]``; pairs below ``min_weight`` are dropped (they change no count by more than it).
        Primitive pairs of consecutive steps form one segment (its states are the leaf states of
        those steps and of the step after the last). A macro pair is a segment of its own whose
        end state repeats its start state: where the child returned is a distribution under the
        posterior, not one state, and the statistics (``mu_D``, ``nu_D``) do not read it.
        """
        segs: list[Segment] = []
        for i, (states, table) in enumerate(zip(self.states, self.counts, strict=True)):
            for ctx, w in table.items():
                p = self.problems[ctx]
                prim = self.primitive[ctx]
                leaf = _leaf_states(p, states)
                T = w.shape[0]
                # primitive pairs: at most one column per step (the observed action)
                wp = np.where(prim[None, :], w, 0.0)
                a_p = wp.argmax(axis=1)
                w_p = wp[np.arange(T), a_p]
                keep = w_p > min_weight
                t = 0
                while t < T:
                    if not keep[t]:
                        t += 1
                        continue
                    u = t
                    while u < T and keep[u]:
                        u += 1
                    st = leaf[t : u + 1].copy()
                    if st[-1] < 0:
                        st[-1] = st[-2]
                    steps = np.arange(t, u + 1, dtype=np.int64)
                    segs.append(Segment(ctx, st, a_p[t:u].astype(np.int64), i, steps, w_p[t:u].copy()))
                    t = u
                for t, a in zip(*np.nonzero((~prim)[None, :] & (w > min_weight)), strict=True):
                    x = int(leaf[t])
                    segs.append(
                        Segment(
                            ctx,
                            np.array([x, x], dtype=np.int64),
                            np.array([int(a)], dtype=np.int64),
                            i,
                            np.array([t, t + 1], dtype=np.int64),
                            np.array([float(w[t, a])]),
                        )
                    )
        segs.sort(key=lambda s: (s.trajectory, int(s.steps[0]), len(s.context)))
        return Demonstrations(self.hierarchy, segs, n_trajectories=len(self))


# ---- policies -----------------------------------------------------------------------------------
def soft_log_policies(
    problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem],
    rewards: Mapping[Context, np.ndarray] | Mapping[str, np.ndarray],
    *,
    tol: float = 1e-8,
    **solver_options: Any,
) -> dict[Context, np.ndarray]:
    """Soft (temperature 1) log-policies ``log pi(a | x) = Q(x, a) - V(x)`` of leaf rewards.

    Parameters
    ----------
    problems : leaf problems
    rewards : mapping context (or label) -> float array (S_kappa,)
        A state reward per context, e.g. :meth:`chirl.CHIRL.rewards`.
    tol, **solver_options
        Passed to :func:`hmdp.solvers.soft_value_iteration` (``n_threads`` 1 on small leaves,
        ``method`` ``"auto"``, as :func:`chirl._maxent.maxent_step`).

    Returns
    -------
    dict Context -> float array (S_kappa, A_kappa)
        ``-inf`` where an action is unavailable and on the leaf's terminal rows (no decision
        is taken there).
    """
    from hmdp.solvers import soft_value_iteration

    probs = list(problems.values()) if isinstance(problems, Mapping) else list(problems)
    by_label = {p.context.label: p for p in probs}
    out: dict[Context, np.ndarray] = {}
    for key, r in rewards.items():
        label = key.label if isinstance(key, Context) else str(key)
        p = by_label.get(label)
        if p is None:
            continue
        m = _as_smdp(p.model)
        arr = np.ascontiguousarray(r, dtype=np.float64)
        if arr.shape != (m.n_states,):
            raise ConfigError(f"context {label!r}: reward must have shape ({m.n_states},); got {arr.shape}")
        opts = {"n_threads": 1, "method": "auto", **solver_options}
        soft = soft_value_iteration(m, rewards=arr, tol=tol, **opts)
        q = np.asarray(soft.q, dtype=np.float64)
        v = np.asarray(soft.values, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            lp = np.where(m.available, q - v[:, None], _NEG)
        lp[np.asarray(m.terminal, dtype=bool)] = _NEG
        out[p.context] = lp
    return out


def uniform_log_policies(
    problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem],
) -> dict[Context, np.ndarray]:
    """Soft log-policies of a zero reward on every leaf (EM's uniform start)."""
    probs = list(problems.values()) if isinstance(problems, Mapping) else list(problems)
    return soft_log_policies(probs, {p.context: np.zeros(p.n_states) for p in probs})


def _leaf_states(p: LeafProblem, flat: np.ndarray) -> np.ndarray:
    if p.state_map is None:
        return np.asarray(flat, dtype=np.int64)
    sm = p.state_map
    ok = (flat >= 0) & (flat < sm.shape[0])
    return np.where(ok, sm[np.clip(flat, 0, sm.shape[0] - 1)], -1).astype(np.int64)


# ---- input --------------------------------------------------------------------------------------
def _trajectories(trajectories: Any, action_names: Sequence[str]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Normalise trajectories to (states (T+1,), primitive action indices (T,)) int64 pairs."""
    if hasattr(trajectories, "states") and hasattr(trajectories, "actions"):
        items: list[Any] = list(zip(trajectories.states, trajectories.actions, strict=True))
    else:
        items = list(trajectories)
    col = {a: i for i, a in enumerate(action_names)}
    out = []
    for i, item in enumerate(items):
        try:
            states, actions = item[0], item[1]
        except (TypeError, IndexError, KeyError):
            raise DemonstrationError(
                f"trajectory {i}: expected (states, actions, ...); got {item!r}"
            ) from None
        st = []
        for t, x in enumerate(states):
            idx = getattr(x, "index", x)
            if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)):
                raise DemonstrationError(f"trajectory {i}, step {t}: state {x!r} is not a flat state index")
            st.append(int(idx))
        ac = []
        for t, a in enumerate(actions):
            if isinstance(a, str):
                if a not in col:
                    raise DemonstrationError(
                        f"trajectory {i}, step {t}: unknown action {a!r}; actions: {', '.join(action_names)}"
                    )
                ac.append(col[a])
            elif isinstance(a, (int, np.integer)) and not isinstance(a, bool) and 0 <= int(a) < len(col):
                ac.append(int(a))
            else:
                raise DemonstrationError(
                    f"trajectory {i}, step {t}: action {a!r} is not an action of the model"
                )
        if len(st) != len(ac) + 1:
            raise DemonstrationError(
                f"trajectory {i}: {len(st)} states for {len(ac)} actions; need one state more than actions"
            )
        if not ac:
            raise DemonstrationError(f"trajectory {i}, step 0: empty trajectory (no action)")
        out.append((np.asarray(st, dtype=np.int64), np.asarray(ac, dtype=np.int64)))
    return out


def _policy_tables(
    policy: Any, problems: Any, hierarchy: ContextHierarchy
) -> tuple[dict[Context, LeafProblem], dict[Context, np.ndarray]]:
    """Leaf problems and log-policies by context from ``policy`` (a CHIRL learner or a mapping)."""
    from chirl._learner import CHIRL

    if isinstance(policy, CHIRL):
        table = dict(policy.problems)
        return table, soft_log_policies(table, policy.rewards(), **policy.config["solver_options"])
    if problems is None:
        raise ConfigError("infer_contexts: pass problems= with a mapping of per-context policies")
    table = problems_by_context(hierarchy, problems)
    if not isinstance(policy, Mapping):
        raise CHIRLTypeError(
            "policy must be a CHIRL learner or a mapping context -> log-policy array (S_kappa, A_kappa); "
            f"got {type(policy).__name__}"
        )
    out: dict[Context, np.ndarray] = {}
    for key, lp in policy.items():
        ctx = hierarchy.context(key)
        p = table.get(ctx)
        if p is None:
            raise ConfigError(f"policy of context {ctx.label!r} has no leaf problem")
        arr = np.asarray(lp, dtype=np.float64)
        if arr.shape != (p.n_states, p.n_actions):
            raise ConfigError(
                f"log-policy of context {ctx.label!r} must have shape ({p.n_states}, {p.n_actions}); "
                f"got {arr.shape}"
            )
        out[ctx] = arr
    return table, out


def _clamp(labels: Sequence[Any] | None, n: int) -> list[Any]:
    if labels is None:
        return [None] * n
    if len(labels) != n:
        raise ConfigError(f"labels: {len(labels)} entries for {n} trajectories (None for an unlabelled one)")
    return list(labels)


# ---- the two models ------------------------------------------------------------------------------
def infer_contexts(
    hierarchy_or_graph: Any,
    trajectories: Any,
    policy: Any,
    *,
    problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem] | None = None,
    prior: Mapping[Context | str, float] | np.ndarray | None = None,
    labels: Sequence[Sequence[Any] | None] | None = None,
    hierarchy: ContextHierarchy | None = None,
) -> ContextPosterior:
    """Compute the exact posterior over each step's context by forward-backward in log space.

    See the module docstring for the two models and their cost.

    Parameters
    ----------
    hierarchy_or_graph : ContextHierarchy or hmdp.taskgraph.TaskGraph
        A hierarchy: contexts fixed for a whole episode. A task graph: MAXQ call stacks with
        call-and-return semantics; its contexts are ``ContextHierarchy.from_taskgraph(graph)``
        (or the problems' hierarchy).
    trajectories : sequence of (states (T+1,), actions (T,), ...), or ExpertTrajectories
        Flat states (indices or hmdp States) and primitive actions (names or indices into the
        flat model's actions); anything after the actions (labels) is ignored.
    policy : CHIRL or mapping context -> float array (S_kappa, A_kappa)
        A learner (its problems and the soft policies of its current rewards), or log-policies
        per context on their leaf states (:func:`soft_log_policies`) with ``problems``.
    problems : leaf problems, optional
        Needed with a mapping ``policy``: their ``state_map`` and actions place the steps.
    prior : mapping context -> probability, or array (K,), optional
        Episode-fixed contexts only: the prior over the contexts with a policy (default uniform).
    labels : sequence, optional
        One entry per trajectory: None (unlabelled) or its T context labels, to which the
        latent of each step is then restricted (semi-supervised EM).
    hierarchy : ContextHierarchy, optional
        Task graphs only: the contexts of the call paths (default: the learner's, else
        ``ContextHierarchy.from_taskgraph(graph)``).

    Returns
    -------
    ContextPosterior

    Raises
    ------
    DemonstrationError
        When a trajectory has probability 0 under every latent context: the message names the
        trajectory and the first step that no context explains.
    """
    from hmdp.taskgraph import TaskGraph

    if isinstance(hierarchy_or_graph, ContextHierarchy):
        return _infer_episode(hierarchy_or_graph, trajectories, policy, problems, prior, labels)
    if isinstance(hierarchy_or_graph, TaskGraph) or hasattr(hierarchy_or_graph, "paths"):
        if prior is not None:
            raise ConfigError("prior= is for contexts fixed per episode; a task graph's root policy sets it")
        return _infer_stacks(hierarchy_or_graph, trajectories, policy, problems, labels, hierarchy)
    raise CHIRLTypeError(
        f"infer_contexts needs a ContextHierarchy or a TaskGraph; got {type(hierarchy_or_graph).__name__}"
    )


def _infer_episode(
    hierarchy: ContextHierarchy,
    trajectories: Any,
    policy: Any,
    problems: Any,
    prior: Any,
    labels: Any,
) -> ContextPosterior:
    table, logpi = _policy_tables(policy, problems, hierarchy)
    ctxs = [c for c in hierarchy.contexts if c in logpi]
    if not ctxs:
        raise ConfigError("infer_contexts: no context has a policy")
    K = len(ctxs)
    first = table[ctxs[0]]
    trajs = _trajectories(trajectories, first.actions)
    if prior is None:
        logprior = np.full(K, -math.log(K))
    else:
        if isinstance(prior, Mapping):
            pr = np.zeros(K)
            for k, v in prior.items():
                c = hierarchy.context(k)
                if c not in ctxs:
                    raise ConfigError(f"prior names context {c.label!r}, which has no policy")
                pr[ctxs.index(c)] = float(v)
        else:
            pr = np.asarray(prior, dtype=np.float64)
        if pr.shape != (K,) or not np.all(np.isfinite(pr)) or (pr < 0).any() or pr.sum() <= 0:
            raise ConfigError(f"prior must be {K} numbers >= 0 with a positive sum; got {pr!r}")
        with np.errstate(divide="ignore"):
            logprior = np.log(pr / pr.sum())
    cols = {c: np.array([table[c].action_index(a) for a in first.actions], dtype=np.int64) for c in ctxs}
    clamp = _clamp(labels, len(trajs))
    margs, lls, counts = [], [], []
    for i, (s, a) in enumerate(trajs):
        T = a.shape[0]
        steps = np.empty((K, T))
        for k, c in enumerate(ctxs):
            x = _leaf_states(table[c], s[:-1])
            lp = logpi[c]
            val = np.full(T, _NEG)
            ok = x >= 0
            val[ok] = lp[x[ok], cols[c][a[ok]]]
            steps[k] = val
        score = logprior + steps.sum(axis=1)
        if clamp[i] is not None:
            lab = [hierarchy.context(x) for x in clamp[i]]
            if len(set(lab)) != 1 or len(lab) != T:
                raise DemonstrationError(
                    f"trajectory {i}: an episode-fixed context needs one label repeated for its {T} steps"
                )
            score = np.where(np.array([c == lab[0] for c in ctxs]), score, _NEG)
        ll = _logsumexp(score)
        if not np.isfinite(ll):
            alive = np.isfinite(np.cumsum(steps, axis=1) + logprior[:, None]).any(axis=0)
            t = int(np.argmin(alive)) if not alive.all() else 0
            raise DemonstrationError(
                f"trajectory {i}, step {t}: no context explains the trajectory (probability 0 under all)"
            )
        q = np.exp(score - ll)
        margs.append(np.broadcast_to(q, (T, K)).copy())
        lls.append(ll)
        cnt: dict[Context, np.ndarray] = {}
        for k, c in enumerate(ctxs):
            if q[k] > 0:
                w = np.zeros((T, table[c].n_actions))
                w[np.arange(T), cols[c][a]] = q[k]
                cnt[c] = w
        counts.append(cnt)
    return ContextPosterior(
        hierarchy=hierarchy,
        latent=tuple(ctxs),
        labels=tuple(c.label for c in ctxs),
        marginals=tuple(margs),
        log_likelihood=np.asarray(lls, dtype=np.float64),
        states=tuple(s for s, _ in trajs),
        counts=tuple(counts),
        problems={c: table[c] for c in ctxs},
        primitive={c: np.ones(table[c].n_actions, dtype=bool) for c in ctxs},
    )


def _logsumexp(x: np.ndarray, axis: int | None = None) -> Any:
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    return out.item() if axis is None else np.squeeze(out, axis=axis)


@dataclass(frozen=True, eq=False)
class _StackModel:
    """The call-stack chain of a task graph, as index tables."""

    paths: tuple[tuple[str, ...], ...]  # [F] call paths (frames), parents before children
    children: tuple[tuple[str, ...], ...]  # [F] child names of each frame's subtask
    child_frame: tuple[np.ndarray, ...]  # [F] (n_children,) frame index of a subtask child, -1 primitive
    child_prim: tuple[np.ndarray, ...]  # [F] (n_children,) primitive index of a primitive child, -1 else
    stacks: np.ndarray  # [Z] frame index of each stack that calls a primitive
    terminal: np.ndarray  # [F, S] bool: frame's subtask terminal at a flat state
    available: np.ndarray  # [S, A] bool: the MDP's available actions
    contexts: tuple[Context | None, ...]  # [F] context of each frame (None: not a context)
    descent: tuple[tuple[int, int, tuple[tuple[int, int], ...]], ...]  # (d, z, ((frame, child col), ...))


def _stack_model(graph: Any, hierarchy: ContextHierarchy) -> _StackModel:
    paths = tuple(tuple(p) for p in graph.paths())
    index = {p: f for f, p in enumerate(paths)}
    mdp = graph.mdp
    prim = {a: i for i, a in enumerate(mdp.actions)}
    include_root = paths[0][0] in hierarchy.variables
    children, cframe, cprim, ctxs = [], [], [], []
    for p in paths:
        kids = tuple(graph.subtask(p[-1]).children)
        children.append(kids)
        cframe.append(
            np.array([index.get((*p, k), -1) if k not in prim else -1 for k in kids], dtype=np.int64)
        )
        cprim.append(np.array([prim.get(k, -1) for k in kids], dtype=np.int64))
        below = p if include_root else p[1:]
        ctx = None
        if below:
            try:
                ctx = hierarchy.context(list(below))
            except ValueError:
                ctx = None
        ctxs.append(ctx)
    stacks = np.array([f for f in range(len(paths)) if (cprim[f] >= 0).any()], dtype=np.int64)
    terminal = np.stack([np.asarray(graph.subtask(p[-1]).terminal, dtype=bool) for p in paths])
    descent = []
    for d, pd in enumerate(paths):
        for zi, z in enumerate(stacks):
            pz = paths[int(z)]
            if pz[: len(pd)] != pd:
                continue
            steps = []
            for k in range(len(pd) - 1, len(pz) - 1):
                f = index[pz[: k + 1]]
                steps.append((f, children[f].index(pz[k + 1])))
            descent.append((d, zi, tuple(steps)))
    return _StackModel(
        paths,
        tuple(children),
        tuple(cframe),
        tuple(cprim),
        stacks,
        terminal,
        np.asarray(mdp.available, dtype=bool),
        tuple(ctxs),
        tuple(descent),
    )


def _frame_log_policy(
    model: _StackModel,
    f: int,
    s: np.ndarray,
    table: Mapping[Context, LeafProblem],
    logpi: Mapping[Context, np.ndarray],
) -> np.ndarray:
    """``log pi_f(child | s_t)`` of frame ``f`` at the states ``s`` (T,), shape (T, n_children)."""
    cf, cp = model.child_frame[f], model.child_prim[f]
    T = s.shape[0]
    callable_ = np.empty((T, cf.shape[0]), dtype=bool)
    for j in range(cf.shape[0]):
        if cp[j] >= 0:
            callable_[:, j] = model.available[s, cp[j]]
        else:
            callable_[:, j] = ~model.terminal[cf[j], s] if cf[j] >= 0 else False
    ctx = model.contexts[f]
    if ctx is None or ctx not in logpi:
        n = callable_.sum(axis=1, keepdims=True)
        with np.errstate(divide="ignore"):
            return np.where(callable_, -np.log(np.maximum(n, 1)), _NEG)
    p = table[ctx]
    lp = logpi[ctx]
    x = _leaf_states(p, s)
    cols = np.array([p.action_index(k) if k in p.actions else -1 for k in model.children[f]], dtype=np.int64)
    out = np.full((T, cf.shape[0]), _NEG)
    ok = x >= 0
    for j, c in enumerate(cols):
        if c >= 0:
            out[ok, j] = lp[x[ok], c]
    return np.where(callable_, out, _NEG)


def _infer_stacks(
    graph: Any,
    trajectories: Any,
    policy: Any,
    problems: Any,
    labels: Any,
    hierarchy: ContextHierarchy | None,
) -> ContextPosterior:
    from chirl._learner import CHIRL

    if hierarchy is None:
        hierarchy = policy.hierarchy if isinstance(policy, CHIRL) else ContextHierarchy.from_taskgraph(graph)
    table, logpi = _policy_tables(policy, problems, hierarchy)
    model = _stack_model(graph, hierarchy)
    F, Z = len(model.paths), model.stacks.shape[0]
    stack_ctx = [model.contexts[int(z)] for z in model.stacks]
    stack_label = tuple(
        c.label if c is not None else "/".join(model.paths[int(z)])
        for c, z in zip(stack_ctx, model.stacks, strict=True)
    )
    trajs = _trajectories(trajectories, graph.mdp.actions)
    clamp = _clamp(labels, len(trajs))
    # frames of each stack, root first, and the cut table per stack
    chain = [
        [f for f in range(F) if model.paths[int(z)][: len(model.paths[f])] == model.paths[f]]
        for z in model.stacks
    ]
    for fr in chain:
        fr.sort(key=lambda f: len(model.paths[f]))
    prim_col = [np.full(graph.mdp.n_actions, -1, dtype=np.int64) for _ in range(Z)]
    for zi, z in enumerate(model.stacks):
        for j, a in enumerate(model.child_prim[int(z)]):
            if a >= 0:
                prim_col[zi][a] = j
    margs, lls, counts = [], [], []
    for i, (s, a) in enumerate(trajs):
        T = a.shape[0]
        sd = s[:-1]
        lp = [_frame_log_policy(model, f, sd, table, logpi) for f in range(F)]
        emit = np.full((T, Z), _NEG)
        for zi, z in enumerate(model.stacks):
            col = prim_col[zi][a]
            ok = col >= 0
            emit[ok, zi] = lp[int(z)][np.flatnonzero(ok), col[ok]]
        if clamp[i] is not None:
            lab = [hierarchy.context(x).label for x in clamp[i]]
            if len(lab) != T:
                raise DemonstrationError(f"trajectory {i}: {len(lab)} labels for {T} steps")
            allowed = np.array([[stack_label[zi] == lab[t] for zi in range(Z)] for t in range(T)])
            emit = np.where(allowed, emit, _NEG)
        logE = np.full((T, F, Z), _NEG)
        for d, zi, steps in model.descent:
            v = emit[:, zi].copy()
            for f, j in steps:
                v = v + lp[f][:, j]
            logE[:, d, zi] = v
        # cut of each stack at s_t (t >= 1): index of the decision stack, -1 when the root returns
        cut = np.empty((T, Z), dtype=np.int64)
        cut[0] = 0
        for zi in range(Z):
            fr = chain[zi]
            term = model.terminal[fr][:, s[1:T]]  # (len(fr), T-1)
            anyt = term.any(axis=0)
            first = term.argmax(axis=0)
            prev = np.array([*fr, fr[-1]], dtype=np.int64)
            cut[1:, zi] = np.where(anyt, np.where(first == 0, -1, prev[np.maximum(first - 1, 0)]), fr[-1])
        M = np.full((T, Z, Z), _NEG)
        for t in range(1, T):
            c = cut[t]
            ok = c >= 0
            M[t][ok] = logE[t][c[ok]]
        alpha = np.full((T, Z), _NEG)
        alpha[0] = logE[0, 0]
        for t in range(1, T):
            alpha[t] = _logsumexp(alpha[t - 1][:, None] + M[t], axis=0)
            if not np.isfinite(alpha[t]).any():
                break
        ll = _logsumexp(alpha[T - 1])
        if not np.isfinite(ll):
            bad = next((t for t in range(T) if not np.isfinite(alpha[t]).any()), T - 1)
            raise DemonstrationError(
                f"trajectory {i}, step {bad}: no call stack of the task graph explains this step (the "
                "trajectory has probability 0: an action no stack can take there, or a return at the root)"
            )
        beta = np.zeros((T, Z))
        for t in range(T - 1, 0, -1):
            beta[t - 1] = _logsumexp(M[t] + beta[t][None, :], axis=1)
        with np.errstate(invalid="ignore"):
            gamma = np.exp(alpha + beta - ll)
        gamma = np.nan_to_num(gamma)
        # expected decisions: weight of (decision stack d, stack z) at each step
        wdz = np.zeros((T, F, Z))
        wdz[0, 0] = gamma[0]
        for t in range(1, T):
            with np.errstate(invalid="ignore"):
                xi = np.nan_to_num(np.exp(alpha[t - 1][:, None] + M[t] + beta[t][None, :] - ll))
            c = cut[t]
            for zp in range(Z):
                if c[zp] >= 0:
                    wdz[t, c[zp]] += xi[zp]
        fw = [np.zeros((T, len(model.children[f]))) for f in range(F)]
        for d, zi, steps in model.descent:
            w = wdz[:, d, zi]
            if not w.any():
                continue
            for f, j in steps:
                fw[f][:, j] += w
        rows = np.arange(T)
        for zi, z in enumerate(model.stacks):
            col = prim_col[zi][a]
            ok = col >= 0
            np.add.at(fw[int(z)], (rows[ok], col[ok]), gamma[ok, zi])
        cnt: dict[Context, np.ndarray] = {}
        for f in range(F):
            ctx = model.contexts[f]
            if ctx is None or ctx not in table or not fw[f].any():
                continue
            p = table[ctx]
            w = np.zeros((T, p.n_actions))
            for j, k in enumerate(model.children[f]):
                if k in p.actions:
                    w[:, p.action_index(k)] += fw[f][:, j]
            cnt[ctx] = cnt[ctx] + w if ctx in cnt else w
        margs.append(gamma)
        lls.append(ll)
        counts.append(cnt)
    prim_names = set(graph.mdp.actions)
    return ContextPosterior(
        hierarchy=hierarchy,
        latent=tuple(model.paths[int(z)] for z in model.stacks),
        labels=stack_label,
        marginals=tuple(margs),
        log_likelihood=np.asarray(lls, dtype=np.float64),
        states=tuple(s for s, _ in trajs),
        counts=tuple(counts),
        problems=dict(table),
        primitive={c: np.array([a in prim_names for a in p.actions], dtype=bool) for c, p in table.items()},
    )
