"""Any :class:`~hmdp.TabularMDP` as a gymnasium environment.

``make_env(mdp)`` returns a :class:`TabularEnv`, a ``gymnasium.Env`` with
``Discrete(S)`` observations (state indices) and ``Discrete(A)`` actions, so RL
baselines and :func:`hmdp.execution.execute` (``env=...``) run on our own domains at
any size::

    from hmdp.envs import make_env
    env = make_env(taxi.make(size=10).mdp, max_episode_steps=200)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

The other way round, :func:`from_gymnasium` turns a toy-text environment's transition
table ``env.unwrapped.P`` into a :class:`~hmdp.TabularMDP` whose values equal value
iteration on ``P`` at every state of the environment.

gymnasium is an optional extra (``pip install hmdp-chirl[gym]``): this module imports
without it and loads it on first use.

Registered environments
-----------------------
Importing this module with gymnasium installed registers our domains (:func:`register_envs`),
so they have specs and ``gymnasium.make`` builds them::

    import gymnasium, hmdp.envs
    env = gymnasium.make("hmdp/Taxi-v0", size=10, terminals=4, slip=0.2)
    env.spec.id                                    # "hmdp/Taxi-v0"

- ``hmdp/Taxi-v0``: :func:`hmdp.domains.taxi.make_mdp` (``size, terminals, slip, fickle, gamma,
  fickle_probability, rules``), truncated at 200 steps as gymnasium's Taxi;
- ``hmdp/GoalNav-v0``: :func:`hmdp.domains.goalnav.make_mdp` (``gamma, size, slip, terminals,
  episode_end``), 200 steps;
- ``hmdp/JctNav-v0``: one context's model of :func:`hmdp.domains.jctnav.make` (``context``,
  default ``("RS", "ST")``, ``seed, size, gamma, slip, junction, pass_reward, wrong_exit_reward``),
  200 steps.

Each also takes :class:`TabularEnv`'s ``invalid_action`` and ``render_mode``. Without importing
this module first, ``gymnasium.make("hmdp.envs:hmdp/Taxi-v0")`` imports it itself.
gymnasium 1.x has no plugin entry points (``gymnasium.envs`` in ``setup.cfg`` is not read), so
registration happens here.

Done per transition
-------------------
``P[s][a]`` lists ``(p, s', r, done)``; value iteration on it is

    V(s) = max_a sum p (r + gamma (1 - done) V(s')),

so ``done`` belongs to the *transition*: the same ``s'`` may be entered by a done and
by a not-done transition, and ``s'`` keeps a value of its own (Taxi-v4: the delivered
state ``(taxi at B, passenger at B, destination B)`` is worth ``-1 + 20 gamma`` in ``P``,
pick up and deliver again, yet the delivery entering it ends the episode). A terminal
state of ours has value 0, so it can stand for ``s'`` only where ``P`` itself gives 0: a
state whose every transition is done with reward 0 (FrozenLake's holes and goal). Where
some done transition enters any other state, :func:`from_gymnasium` doubles the space
with a first variable ``episode`` in ``("running", "ended")``: states ``0 .. S-1`` are
gymnasium's, in its own index order, and a done transition into ``s'`` enters the
terminal copy ``S + s'`` instead. The copies are entered only by done transitions, so
the first ``S`` values are exactly those of ``P``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from hmdp._episodes import EPISODE, EPISODE_VALUES, ended_layout
from hmdp._errors import ModelError, ModelTypeError
from hmdp._mdp import TabularMDP, _gym_space_and_actions

if TYPE_CHECKING:
    from hmdp._gym_env import TabularEnv

__all__ = [
    "ENV_IDS",
    "EPISODE",
    "EPISODE_VALUES",
    "TabularEnv",
    "from_gymnasium",
    "gymnasium_states",
    "make_env",
    "register_envs",
]

#: gymnasium ids of our registered environments -> the entry point that builds each
ENV_IDS: dict[str, str] = {
    "hmdp/Taxi-v0": "hmdp._gym_env:taxi_env",
    "hmdp/GoalNav-v0": "hmdp._gym_env:goalnav_env",
    "hmdp/JctNav-v0": "hmdp._gym_env:jctnav_env",
}
_MAX_EPISODE_STEPS = 200


def register_envs() -> list[str]:
    """Register :data:`ENV_IDS` with gymnasium (done on import when gymnasium is installed).

    Idempotent: an id already in ``gymnasium.registry`` is left as it is.

    Returns
    -------
    list of str
        The ids registered by this call.

    Raises
    ------
    ImportError
        If gymnasium is not installed.
    """
    try:
        gymnasium = importlib.import_module("gymnasium")
    except ModuleNotFoundError as exc:
        raise ImportError(
            "register_envs needs gymnasium (the optional 'gym' extra): pip install 'hmdp-chirl[gym]'"
        ) from exc
    done = []
    for env_id, entry_point in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=entry_point,
            max_episode_steps=_MAX_EPISODE_STEPS,
            disable_env_checker=False,
        )
        done.append(env_id)
    return done


def _gym_module() -> Any:
    try:
        return importlib.import_module("hmdp._gym_env")
    except ModuleNotFoundError as exc:
        if exc.name == "gymnasium" or (exc.name or "").startswith("gymnasium."):
            raise ImportError(
                "hmdp.envs needs gymnasium (the optional 'gym' extra): pip install 'hmdp-chirl[gym]'"
            ) from exc
        raise


def make_env(
    mdp: TabularMDP,
    *,
    max_episode_steps: int | None = None,
    invalid_action: str = "raise",
    invalid_reward: float = 0.0,
    render_mode: str | None = None,
) -> TabularEnv:
    """Wrap ``mdp`` as a gymnasium environment.

    Parameters
    ----------
    mdp : TabularMDP
        The model to simulate.
    max_episode_steps : int, optional
        Truncate after this many steps (gymnasium's Taxi uses 200).
    invalid_action : {"raise", "stay"}
        Behaviour of an action unavailable in the current state.
    invalid_reward : float
        Reward of a refused action under ``invalid_action="stay"``.
    render_mode : {"ansi"}, optional
        Text rendering of the current state.

    Returns
    -------
    TabularEnv
        See :class:`hmdp._gym_env.TabularEnv` for the step semantics.
    """
    cls = _gym_module().TabularEnv
    return cls(
        mdp,
        max_episode_steps=max_episode_steps,
        invalid_action=invalid_action,
        invalid_reward=invalid_reward,
        render_mode=render_mode,
    )


def from_gymnasium(env: Any, gamma: float) -> TabularMDP:
    """Build the exact model of a gymnasium toy-text environment from ``env.unwrapped.P``.

    Parameters
    ----------
    env : gymnasium.Env
        An environment whose unwrapped form has the transition table ``P`` (Taxi-v4,
        FrozenLake-v1, CliffWalking-v1, ...): ``P[s][a]`` a list of
        ``(probability, next_state, reward, done)``.
    gamma : float
        Discount.

    Returns
    -------
    TabularMDP
        ``S`` states (gymnasium's) when every done transition enters a state that ``P``
        values at 0 (every transition out of it done with reward 0; those states are
        terminal); otherwise ``2 S`` states, the first variable ``episode`` marking the
        terminal copies entered by done transitions (module docstring). Either way
        state ``s < S`` is gymnasium's state ``s`` and its value is that of value
        iteration on ``P``. Taxi gets its factored space (row, col, passenger,
        destination) and action names; grid worlds with ``nrow/ncol`` or ``shape`` get
        (row, col). ``initial`` is ``initial_state_distrib`` where the environment has one.

    Raises
    ------
    ModelTypeError
        If the environment has no transition table ``P``.
    ModelError
        If ``P`` is ragged or names states outside ``0 .. S-1``.

    Notes
    -----
    gymnasium's ``fickle_passenger`` Taxi changes the destination inside ``step()``,
    outside ``P``: the model is then not the whole environment (use
    :func:`hmdp.domains.taxi.make` with ``fickle=True`` for a true MDP).
    """
    u = getattr(env, "unwrapped", env)
    P = getattr(u, "P", None)
    if not isinstance(P, dict) or not P:
        raise ModelTypeError(
            f"from_gymnasium needs an environment with a transition table env.unwrapped.P; "
            f"{type(u).__name__} has none"
        )
    S = len(P)
    A = len(P[0])
    entries: list[tuple[int, int, float, float, bool]] = []  # (row s*A + a, s', p, r, done)
    for s in range(S):
        if s not in P or len(P[s]) != A:
            have = "no entry" if s not in P else f"{len(P[s])} actions"
            raise ModelError(f"env.P[{s}] has {have}; expected {A} actions")
        for a in range(A):
            for p, s2, r, done in P[s][a]:
                entries.append((s * A + a, int(s2), float(p), float(r), bool(done)))
    rows = np.array([e[0] for e in entries], dtype=np.int64)  # [n]
    cols = np.array([e[1] for e in entries], dtype=np.int64)  # [n]
    probs = np.array([e[2] for e in entries], dtype=np.float64)  # [n]
    rew = np.array([e[3] for e in entries], dtype=np.float64)  # [n]
    done = np.array([e[4] for e in entries], dtype=bool)  # [n]
    bad = (cols < 0) | (cols >= S)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ModelError(
            f"env.P[{rows[k] // A}][{rows[k] % A}] names next state {cols[k]}, outside 0 .. {S - 1}"
        )
    src = rows // A
    # P values a state at 0 under every policy iff each of its transitions is done and pays 0:
    # only such a state can be one of our terminal states (value 0) as it stands.
    lively = np.zeros(S, dtype=bool)  # [S] some transition out of s continues or pays
    np.logical_or.at(lively, src, ~done | (rew != 0.0))
    inert = ~lively
    rsum = np.bincount(rows, weights=probs * rew, minlength=S * A)  # [S*A]
    space, actions = _gym_space_and_actions(u, S, A)
    init = getattr(u, "initial_state_distrib", None)
    initial = None if init is None else np.asarray(init, dtype=np.float64).ravel() / np.sum(init)
    live = probs > 0
    redirect = done & live & ~inert[cols]  # [n] done transitions into states P values on their own
    if not redirect.any():
        T = sp.csr_matrix((probs, (rows, cols)), shape=(S * A, S))
        return TabularMDP(
            T, rsum.reshape(S, A), gamma, terminal=inert, initial=initial, space=space, actions=actions
        )
    # Ended copies: episode is the first variable, so index S + s' is the copy of s' and the
    # first S indices keep gymnasium's order.
    big, cols2, terminal = ended_layout(space, cols, redirect, inert)
    T = sp.csr_matrix((probs, (rows, cols2)), shape=(2 * S * A, 2 * S))
    R = np.zeros((2 * S, A))
    R[:S] = rsum.reshape(S, A)
    init2 = None if initial is None else np.concatenate([initial, np.zeros(S)])
    return TabularMDP(T, R, gamma, terminal=terminal, initial=init2, space=big, actions=actions)


def gymnasium_states(mdp: TabularMDP) -> int:
    """Count the leading states of ``mdp`` that are an environment's observations.

    Parameters
    ----------
    mdp : TabularMDP

    Returns
    -------
    int
        ``mdp.n_states // 2`` for a model from :func:`from_gymnasium` with ended copies
        (its first variable is ``episode``), ``mdp.n_states`` otherwise.
    """
    first = mdp.space.variables[0]
    if first.name == EPISODE and first.values == EPISODE_VALUES and mdp.n_states % 2 == 0:
        return mdp.n_states // 2
    return mdp.n_states


try:  # gymnasium is optional: without it this module still imports, and registers nothing
    register_envs()
except ImportError:
    pass


def __getattr__(name: str) -> Any:
    if name == "TabularEnv":
        return _gym_module().TabularEnv
    raise AttributeError(f"module 'hmdp.envs' has no attribute {name!r}")
