"""Call-and-return execution of a hierarchical policy (MAXQ semantics).

The executor keeps a call stack of subtask frames, root first. At every decision
the subtask on top chooses a child with ``policy.act(stack, state)``:

- a *macro* child (a subtask) is pushed; it is callable only where its terminal
  set does not contain the current state;
- a *primitive* child (an action of ``graph.mdp``) is executed: one step of the
  model (or of a gymnasium environment).

After every primitive step the frames are checked for termination **root first**,
and the executor returns from the highest terminated frame: it and every frame above
it are popped (Dietterich 2000, section 3: a subtask ends as soon as the state is
terminal for it or for any subtask above it). The episode ends when the root
returns, i.e. at the root's terminal states, which include the MDP's terminal
states, or when the environment terminates or truncates. This is exactly the call
model the hierarchical solver assumes, so the executed value equals the solved value
(:func:`hmdp.execution.evaluate` computes it without sampling).
"""

from __future__ import annotations

import logging
from collections.abc import Hashable, Sequence
from typing import Any

import numpy as np

from hmdp._errors import ExecutionError, ModelError, ModelTypeError
from hmdp._mdp import TabularMDP
from hmdp._space import State
from hmdp.execution._episode import Call, Decision, Episode
from hmdp.execution._rollout import sample_successors

__all__ = ["execute"]

log = logging.getLogger(__name__)

RNG = np.random.Generator | int | None


def _check_graph(graph: Any) -> TabularMDP:
    mdp = getattr(graph, "mdp", None)
    if not isinstance(mdp, TabularMDP) or not hasattr(graph, "root") or not hasattr(graph, "is_primitive"):
        raise ModelTypeError(f"execute needs a hmdp.taskgraph.TaskGraph; got {type(graph).__name__}")
    return mdp


def _check_policy(policy: Any) -> None:
    if not callable(getattr(policy, "act", None)):
        raise ModelTypeError(
            f"policy must be a HierarchicalPolicy (an object with act(stack, state)); "
            f"got {type(policy).__name__}"
        )


def _check_max_steps(max_steps: Any) -> int:
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)):
        raise ModelTypeError(f"max_steps must be an int; got {type(max_steps).__name__}")
    if max_steps < 0:
        raise ModelError(f"max_steps must be >= 0; got {max_steps}")
    return int(max_steps)


def _check_rng(rng: Any) -> RNG:
    """``rng`` as given when it is a numpy Generator, an int >= 0 or None; else a clear error naming it."""
    if rng is None or isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, bool) or not isinstance(rng, (int, np.integer)):
        raise ModelTypeError(
            f"rng must be a numpy Generator, an int seed or None; got {rng!r} ({type(rng).__name__})"
        )
    if rng < 0:
        raise ModelError(f"rng must be an int seed >= 0 (or a numpy Generator, or None); got {rng}")
    return int(rng)


def _sample(cum: np.ndarray, u: float) -> int:
    """Index of the first cumulative weight above ``u`` (gymnasium's categorical rule)."""
    k = int(np.searchsorted(cum, u, side="right"))
    return min(k, cum.shape[0] - 1)


class _Frame:
    """A call in progress (mutable while running, frozen into a :class:`Call` on return)."""

    __slots__ = ("decisions", "index", "name", "parent", "path", "pending", "start", "subtask")

    def __init__(
        self, index: int, subtask: Any, path: tuple[str, ...], parent: int | None, start: int
    ) -> None:
        self.index = index
        self.subtask = subtask
        self.name: str = subtask.name
        self.path = path
        self.parent = parent
        self.start = start
        self.decisions: list[Decision] = []
        self.pending: tuple[int, State, State, str] | None = None  # an open macro decision


class _Run:
    """State of one execution: the stack, the records, and the step bookkeeping."""

    def __init__(self, graph: Any, mdp: TabularMDP) -> None:
        self.graph = graph
        self.mdp = mdp
        self.space = mdp.space
        self.frames: list[_Frame] = []
        self.calls: list[Call | None] = []
        self.state_idx: list[int] = []
        self.actions: list[str] = []
        self.rewards: list[float] = []
        self.stacks: list[tuple[str, ...]] = []
        self.call_ids: list[tuple[int, ...]] = []

    def state(self, s: int) -> State:
        return self.space.state(s)

    def push(self, subtask: Any, t: int) -> None:
        parent = self.frames[-1].index if self.frames else None
        path = (*self.frames[-1].path, subtask.name) if self.frames else (subtask.name,)
        frame = _Frame(len(self.calls), subtask, path, parent, t)
        self.calls.append(None)
        self.frames.append(frame)

    def pop_from(self, i: int, t: int, s_end: int, ended_by: str | None) -> None:
        """Pop frames i.. (top first), closing their records and their callers' open decisions."""
        end_state = self.state(s_end)
        while len(self.frames) > i:
            frame = self.frames.pop()
            self._close(frame, t, end_state, ended_by)

    def _close(self, frame: _Frame, t: int, end_state: State, ended_by: str | None) -> None:
        # frames are closed top first, so any macro decision of this frame was closed by its child
        self.calls[frame.index] = Call(
            index=frame.index,
            subtask=frame.name,
            path=frame.path,
            parent=frame.parent,
            start=frame.start,
            end=t,
            decisions=tuple(frame.decisions),
            ended_by=ended_by,
        )
        if self.frames:
            caller = self.frames[-1]
            if caller.pending is not None:
                step, st, ab, child = caller.pending
                caller.decisions.append(Decision(step, st, ab, child, True, t, end_state))
                caller.pending = None

    def episode(self, terminated: bool, truncated: bool) -> Episode:
        calls = tuple(c for c in self.calls if c is not None)
        return Episode(
            states=tuple(self.state(s) for s in self.state_idx),
            actions=tuple(self.actions),
            rewards=np.asarray(self.rewards, dtype=np.float64),
            stacks=tuple(self.stacks),
            call_ids=tuple(self.call_ids),
            calls=calls,
            terminated=terminated,
            truncated=truncated,
        )


def execute(
    graph: Any,
    policy: Any,
    start_state: State | Sequence[Hashable] | int | None = None,
    env: Any = None,
    rng: RNG = 0,
    max_steps: int = 10_000,
) -> Episode:
    """Run ``policy`` on ``graph`` by subroutine call and return.

    Parameters
    ----------
    graph : hmdp.taskgraph.TaskGraph
        The task graph; ``graph.mdp`` is the model simulated when ``env`` is None.
    policy : HierarchicalPolicy
        ``policy.act(stack, state) -> child name``: what the subtask on top of ``stack``
        (subtask names from the root to the caller) chooses in ``state``. For a stochastic
        policy (``policy.deterministic`` False) the child is drawn from
        ``policy.probabilities(stack, state)`` with this call's ``rng``.
    start_state : State, tuple of values or int, optional
        Where to start. Without ``env``: sampled from ``graph.mdp.initial`` when None.
        With ``env``: must be None (the episode starts from ``env.reset``'s observation),
        except for an :class:`hmdp.envs.TabularEnv`, which can be reset to a given state.
    env : gymnasium.Env, optional
        An environment whose observations are state indices of ``graph.mdp`` and whose
        actions are its action indices (gymnasium's ``Taxi-v4`` for ``taxi.make(size=5)``,
        or :func:`hmdp.envs.make_env`). ``execute`` calls ``env.reset(seed=rng)`` and then
        steps the environment itself until it terminates or truncates or the root returns.
    rng : numpy Generator, int >= 0 or None
        Seed of the model simulation and of a stochastic policy's choices; with ``env``, also
        the seed passed to ``env.reset`` (a Generator draws one). Same seed, same episode.
    max_steps : int
        Guard on the number of primitive steps; exceeding it raises :class:`~hmdp.ExecutionError`.

    Returns
    -------
    Episode
        States (one more than actions), actions, rewards, call stacks per step, and one
        :class:`Call` record per call frame (its decisions: abstract state, chosen child,
        and where the child returned).

    Raises
    ------
    ExecutionError
        When the policy picks a child the caller does not have, a subtask that is not
        callable (the current state is in its terminal set), an unavailable action, or when
        the episode runs past ``max_steps`` (the partial episode is attached as ``.episode``).
    ModelTypeError
        When ``graph``, ``policy``, ``max_steps`` or ``rng`` has the wrong kind (``rng='x'``),
        or ``env`` lacks ``Discrete`` observation and action spaces: a :class:`TypeError`.
    ModelError
        When ``max_steps`` or an int ``rng`` is negative, or ``env``'s spaces do not match
        ``graph.mdp`` (``Discrete(S)`` observations, ``Discrete(A)`` actions), checked
        before ``env.reset``.
    """
    mdp = _check_graph(graph)
    _check_policy(policy)
    max_steps = _check_max_steps(max_steps)
    rng = _check_rng(rng)
    S, A = mdp.n_states, mdp.n_actions
    gen: np.random.Generator | None = None  # the model's sampler (None when an env steps)
    if env is None:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        choose_rng = gen
        if start_state is None:
            s = _sample(np.cumsum(mdp.initial), float(gen.random()))
        else:
            s = mdp.state_index(start_state)
    else:
        _check_env(env, mdp)
        s = _reset_env(env, start_state, rng, mdp)
        choose_rng = np.random.default_rng(rng)
    stochastic = not getattr(policy, "deterministic", True)
    run = _Run(graph, mdp)
    run.state_idx.append(s)
    root = graph.root
    if root.terminal[s]:
        log.debug("execute: start state %d is terminal for the root; empty episode", s)
        return run.episode(terminated=True, truncated=False)
    run.push(root, 0)
    T = mdp.transitions
    t = 0
    while True:
        top = run.frames[-1]
        stack = tuple(f.name for f in run.frames)
        st = run.state(s)
        child = _sample_child(policy, stack, st, choose_rng) if stochastic else policy.act(stack, st)
        if not isinstance(child, str):
            raise ExecutionError(
                f"policy.act({stack!r}, {st!r}) returned {child!r}; expected a child name (str)"
            )
        if child not in top.subtask.children:
            raise ExecutionError(
                f"subtask {top.name!r} has no child {child!r} (policy.act at {st!r}); "
                f"children: {', '.join(top.subtask.children)}"
            )
        if not graph.is_primitive(child):
            sub = graph[child]
            if sub.terminal[s]:
                raise ExecutionError(
                    f"subtask {top.name!r} called {child!r} at {st!r}, where {child!r} is not callable: "
                    f"the state is in its terminal set (stack {' > '.join(stack)})"
                )
            top.pending = (t, st, top.subtask.projection.project_state(st), child)
            run.push(sub, t)
            continue
        a = graph.primitive_index(child)
        if t >= max_steps:
            err = ExecutionError(
                f"execution did not finish within max_steps={max_steps} primitive steps "
                f"(stack {' > '.join(stack)}, state {st!r}); the partial episode is in .episode"
            )
            run.pop_from(0, t, s, None)
            err.episode = run.episode(terminated=False, truncated=False)  # type: ignore[attr-defined]
            raise err
        if gen is not None:  # simulate the model
            if not mdp.available[s, a]:
                raise ExecutionError(
                    f"subtask {top.name!r} chose action {child!r} at {st!r}, where it is not available"
                )
            s2 = int(sample_successors(T, np.array([s * A + a]), np.array([gen.random()]))[0])
            r = float(mdp.rewards[s, a])
            env_term = env_trunc = False
        else:
            obs, r_env, env_term, env_trunc, _ = env.step(a)
            s2 = _obs_index(obs, S)
            r = float(r_env)
            env_term, env_trunc = bool(env_term), bool(env_trunc)
        top.decisions.append(
            Decision(t, st, top.subtask.projection.project_state(st), child, False, t + 1, run.state(s2))
        )
        run.state_idx.append(s2)
        run.actions.append(child)
        run.rewards.append(r)
        run.stacks.append(stack)
        run.call_ids.append(tuple(f.index for f in run.frames))
        t += 1
        # return from the highest terminated frame (root first)
        for i, frame in enumerate(run.frames):
            if frame.subtask.terminal[s2]:
                run.pop_from(i, t, s2, frame.name)
                break
        if not run.frames:
            return run.episode(terminated=True, truncated=False)
        if env_term or env_trunc:
            if env_term and not mdp.terminal[s2]:
                log.warning(
                    "execute: the env terminated in state %d, which graph.mdp does not mark terminal", s2
                )
            run.pop_from(0, t, s2, None)
            return run.episode(terminated=env_term, truncated=env_trunc and not env_term)
        s = s2


def _sample_child(policy: Any, stack: tuple[str, ...], st: State, rng: np.random.Generator) -> Any:
    """Draw the caller's child from ``policy.probabilities`` (stochastic policies)."""
    probs = policy.probabilities(stack, st)
    names = list(probs)
    if not names:
        raise ExecutionError(f"policy.probabilities({stack!r}, {st!r}) is empty")
    p = np.asarray([probs[n] for n in names], dtype=np.float64)
    total = float(p.sum())
    if not np.isfinite(p).all() or (p < 0).any() or abs(total - 1.0) > 1e-8:
        raise ExecutionError(
            f"policy.probabilities({stack!r}, {st!r}) is not a distribution: {dict(probs)!r}"
        )
    return names[_sample(np.cumsum(p), float(rng.random()) * total)]


def _obs_index(obs: Any, S: int) -> int:
    if isinstance(obs, np.ndarray) and obs.shape == ():
        obs = obs.item()
    if isinstance(obs, bool) or not isinstance(obs, (int, np.integer)):
        raise ExecutionError(
            f"execute(env=...) needs an environment whose observations are state indices; got {obs!r}"
        )
    if not 0 <= int(obs) < S:
        raise ExecutionError(f"env observation {int(obs)} is not a state index of graph.mdp (S = {S})")
    return int(obs)


def _check_env(env: Any, mdp: TabularMDP) -> None:
    """Refuse an env whose spaces are not ``Discrete(S)`` observations and ``Discrete(A)`` actions.

    Without this a mismatched env runs anyway: FrozenLake's first observation 0 is
    Taxi's delivered state 0, and a Taxi graph returned a 0-step "terminated" episode.
    A model from :func:`hmdp.envs.from_gymnasium` with ended copies has ``2 S`` states
    for the env's ``S`` observations.
    """
    from hmdp.envs import gymnasium_states  # lazy: hmdp.envs imports the execution package's users

    where = type(getattr(env, "unwrapped", env)).__name__
    for what, space, sizes in (
        ("observation", getattr(env, "observation_space", None), {mdp.n_states, gymnasium_states(mdp)}),
        ("action", getattr(env, "action_space", None), {mdp.n_actions}),
    ):
        n = getattr(space, "n", None)
        if isinstance(n, np.ndarray) and n.shape == ():
            n = n.item()
        if space is None or isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ModelTypeError(f"execute(env=...) needs a Discrete {what} space; {where} has {space!r}")
        start = int(getattr(space, "start", 0))
        want = " or ".join(f"Discrete({k})" for k in sorted(sizes))
        if int(n) not in sizes or start != 0:
            raise ModelError(
                f"execute(env=...): {where}'s {what} space {space!r} does not match graph.mdp "
                f"({mdp.n_states} states, {mdp.n_actions} actions); expected {want}"
            )


def _reset_env(env: Any, start_state: Any, rng: RNG, mdp: TabularMDP) -> int:
    if isinstance(rng, np.random.Generator):
        seed: int | None = int(rng.integers(2**31 - 1))
    elif rng is None or (isinstance(rng, (int, np.integer)) and not isinstance(rng, bool)):
        seed = None if rng is None else int(rng)
    else:
        raise ModelTypeError(f"rng must be a numpy Generator, an int or None; got {type(rng).__name__}")
    options = None
    if start_state is not None:
        from hmdp.envs import _gym_module

        if not isinstance(getattr(env, "unwrapped", env), _gym_module().TabularEnv):
            raise ExecutionError(
                "execute(env=...) starts from env.reset()'s observation: start_state must be None "
                "(only an hmdp.envs.TabularEnv can be reset to a given state)"
            )
        options = {"state": mdp.state_index(start_state)}
    obs, _ = env.reset(seed=seed, options=options)
    return _obs_index(obs, mdp.n_states)
