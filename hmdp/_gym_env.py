"""The gymnasium ``Env`` behind :mod:`hmdp.envs` (imports gymnasium; loaded lazily).

Kept apart from :mod:`hmdp.envs` so that ``import hmdp.envs`` works without the
optional ``gym`` extra; the class is built on first use of
:func:`hmdp.envs.make_env` or ``hmdp.envs.TabularEnv``.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium
import numpy as np
from gymnasium import spaces

from hmdp._errors import ExecutionError, ModelError, ModelTypeError
from hmdp._mdp import TabularMDP
from hmdp._space import State
from hmdp.execution import sample_successors

__all__ = ["TabularEnv", "goalnav_env", "jctnav_env", "taxi_env"]

InvalidAction = Literal["raise", "stay"]


class TabularEnv(gymnasium.Env[Any, Any]):
    """Any :class:`~hmdp.TabularMDP` as a gymnasium environment.

    Observations are state indices (``Discrete(S)``), actions are action indices
    (``Discrete(A)``, in ``mdp.actions`` order). ``reset`` samples ``mdp.initial``
    with the environment's seeded generator; ``step`` samples the successor from
    ``mdp.transitions`` and pays the model's expected reward ``mdp.rewards[s, a]``
    (the exact reward wherever it is deterministic per pair, as in Taxi). An episode
    terminates on entering a terminal state and is truncated after
    ``max_episode_steps`` steps when that is set.

    Parameters
    ----------
    mdp : TabularMDP
        The model to simulate; any size (sampling reads one CSR row per step).
    max_episode_steps : int, optional
        Truncate episodes after this many steps (``truncated=True``); none by default.
    invalid_action : {"raise", "stay"}
        What a step with an action unavailable in the current state does
        (``mdp.available[s, a]`` false): raise :class:`~hmdp.ModelError`, or leave the
        state unchanged with reward ``invalid_reward``.
    invalid_reward : float
        Reward of a refused action under ``invalid_action="stay"``.
    render_mode : {"ansi"}, optional
        ``"ansi"`` makes :meth:`render` return the current state as text.

    Notes
    -----
    ``reset(options={"state": s})`` starts from a given state (a :class:`~hmdp.State`,
    a tuple of values or an index) instead of sampling ``mdp.initial``. Every step's
    ``info`` holds ``prob`` (probability of the sampled transition), ``action_mask``
    (``int8`` array ``[A]``, as gymnasium's Taxi) and ``state`` (the :class:`~hmdp.State`).
    """

    metadata: dict[str, Any] = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012  # gymnasium's API

    def __init__(
        self,
        mdp: TabularMDP,
        *,
        max_episode_steps: int | None = None,
        invalid_action: InvalidAction = "raise",
        invalid_reward: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(mdp, TabularMDP):
            raise ModelTypeError(f"TabularEnv needs a TabularMDP; got {type(mdp).__name__}")
        if max_episode_steps is not None:
            if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)):
                raise ModelTypeError(
                    f"max_episode_steps must be an int or None; got {type(max_episode_steps).__name__}"
                )
            if max_episode_steps < 1:
                raise ModelError(f"max_episode_steps must be >= 1; got {max_episode_steps}")
        if invalid_action not in ("raise", "stay"):
            raise ModelError(f"invalid_action must be 'raise' or 'stay'; got {invalid_action!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ModelError(
                f"render_mode must be None or one of {self.metadata['render_modes']}; got {render_mode!r}"
            )
        self.mdp = mdp
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.invalid_action: InvalidAction = invalid_action
        self.invalid_reward = float(invalid_reward)
        if not np.isfinite(self.invalid_reward):
            raise ModelError(f"invalid_reward must be finite; got {invalid_reward!r}")
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(mdp.n_states)
        self.action_space = spaces.Discrete(mdp.n_actions)
        self._cum_initial = np.cumsum(mdp.initial)  # [S]
        self._T = mdp.transitions
        self._mask = mdp.available.astype(np.int8)  # [S, A]
        self.s: int | None = None
        self.elapsed_steps = 0
        self.last_action: int | None = None

    # ---- gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        """Start an episode: sample ``mdp.initial`` (or start from ``options["state"]``)."""
        super().reset(seed=seed)
        start = None if options is None else options.get("state")
        if start is not None:
            s = self.mdp.state_index(start)
            if self.mdp.terminal[s]:  # step() would refuse at once: say so where the start is given
                raise ExecutionError(
                    f"reset(options={{'state': ...}}): state {s} {self.mdp.space.state(s)} is terminal; "
                    "an episode cannot start there"
                )
        else:
            u = self.np_random.random()
            s = int(np.searchsorted(self._cum_initial, u, side="right"))
            s = min(s, self.mdp.n_states - 1)
            while self.mdp.initial[s] == 0.0 and s > 0:  # guard round-off past the last positive entry
                s -= 1
        self.s = s
        self.elapsed_steps = 0
        self.last_action = None
        return s, {"prob": 1.0, "action_mask": self._mask[s].copy(), "state": self.mdp.space.state(s)}

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict]:
        """Take one action; returns ``(obs, reward, terminated, truncated, info)``."""
        if self.s is None:
            raise ExecutionError("TabularEnv.step() called before reset()")
        s = self.s
        if self.mdp.terminal[s]:
            raise ExecutionError(
                f"TabularEnv.step() called in terminal state {s}: the episode has ended; call reset()"
            )
        a = self._action(action)
        if not self.mdp.available[s, a]:
            if self.invalid_action == "raise":
                raise ModelError(
                    f"action {self.mdp.actions[a]!r} is not available in state {s} "
                    f"{self.mdp.space.state(s)!r}; available: "
                    f"{', '.join(self.mdp.actions[int(k)] for k in np.flatnonzero(self.mdp.available[s]))}"
                )
            s2, p, r = s, 1.0, self.invalid_reward
        else:
            row = s * self.mdp.n_actions + a
            s2 = int(sample_successors(self._T, np.array([row]), np.array([self.np_random.random()]))[0])
            lo, hi = self._T.indptr[row], self._T.indptr[row + 1]
            p = float(self._T.data[lo:hi][self._T.indices[lo:hi] == s2].sum())
            r = float(self.mdp.rewards[s, a])
        self.s = s2
        self.last_action = a
        self.elapsed_steps += 1
        terminated = bool(self.mdp.terminal[s2])
        truncated = (
            not terminated
            and self.max_episode_steps is not None
            and self.elapsed_steps >= self.max_episode_steps
        )
        info = {"prob": p, "action_mask": self._mask[s2].copy(), "state": self.mdp.space.state(s2)}
        return s2, r, terminated, bool(truncated), info

    def render(self) -> str | None:  # type: ignore[override]  # gymnasium types render loosely
        """Text of the current state under ``render_mode="ansi"``; None otherwise."""
        if self.render_mode != "ansi":
            return None
        if self.s is None:
            return "(not reset)\n"
        last = "" if self.last_action is None else f"  ({self.mdp.actions[self.last_action]})"
        return f"{self.mdp.space.state(self.s)!r}{last}\n"

    # ---- conveniences -------------------------------------------------------------------
    @property
    def state(self) -> State | None:
        """The current :class:`~hmdp.State` (None before the first reset)."""
        return None if self.s is None else self.mdp.space.state(self.s)

    def action_masks(self) -> np.ndarray:
        """Available actions in the current state, ``bool [A]`` (the MaskablePPO convention)."""
        if self.s is None:
            raise ExecutionError("TabularEnv.action_masks() called before reset()")
        return self.mdp.available[self.s].copy()

    def _action(self, action: Any) -> int:
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()
        if isinstance(action, str):
            return self.mdp.action_index(action)
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
            raise ModelTypeError(f"action must be an int in [0, {self.mdp.n_actions}); got {action!r}")
        if not 0 <= int(action) < self.mdp.n_actions:
            raise ModelError(f"action {int(action)} out of range [0, {self.mdp.n_actions})")
        return int(action)


# ---- the registered environments (entry points of hmdp.envs.register_envs) ------------------
def taxi_env(
    size: int = 5,
    terminals: int = 4,
    slip: float = 0.0,
    fickle: bool = False,
    gamma: float = 0.95,
    *,
    fickle_probability: float = 0.3,
    rules: str = "gymnasium",
    invalid_action: InvalidAction = "raise",
    render_mode: str | None = None,
) -> TabularEnv:
    """``gymnasium.make("hmdp/Taxi-v0", ...)``: :func:`hmdp.domains.taxi.make_mdp` as an env.

    Parameters are those of :func:`hmdp.domains.taxi.make_mdp` and of :class:`TabularEnv`;
    the registered spec truncates at 200 steps, as gymnasium's Taxi.
    """
    from hmdp.domains import taxi

    mdp = taxi.make_mdp(
        size, terminals, slip, fickle, gamma, fickle_probability=fickle_probability, rules=rules
    )
    return TabularEnv(mdp, invalid_action=invalid_action, render_mode=render_mode)


def goalnav_env(
    gamma: float = 0.95,
    size: int = 5,
    *,
    slip: float = 0.2,
    terminals: int = 4,
    episode_end: str = "destination",
    invalid_action: InvalidAction = "raise",
    render_mode: str | None = None,
) -> TabularEnv:
    """``gymnasium.make("hmdp/GoalNav-v0", ...)``: :func:`hmdp.domains.goalnav.make_mdp` as an env.

    Parameters are those of :func:`hmdp.domains.goalnav.make_mdp` and of :class:`TabularEnv`;
    the registered spec truncates at 200 steps.
    """
    from hmdp.domains import goalnav

    mdp = goalnav.make_mdp(gamma, size, slip=slip, terminals=terminals, episode_end=episode_end)
    return TabularEnv(mdp, invalid_action=invalid_action, render_mode=render_mode)


def jctnav_env(
    context: Any = ("RS", "ST"),
    seed: int = 0,
    size: int = 32,
    gamma: float = 0.95,
    *,
    slip: float = 0.1,
    junction: tuple[int, int] | None = None,
    pass_reward: float = 1.0,
    wrong_exit_reward: float | None = None,
    invalid_action: InvalidAction = "raise",
    render_mode: str | None = None,
) -> TabularEnv:
    """``gymnasium.make("hmdp/JctNav-v0", ...)``: one context of JctNav as an env.

    The model is :meth:`hmdp.domains.jctnav.JctNavDomain.mdp_for` of ``context`` (a
    ``(rule, intention)`` pair, ``"RS/ST"`` or an index): the shared dynamics with that
    context's reward and start. The other parameters are those of
    :func:`hmdp.domains.jctnav.make` (``seed`` places the junction) and of
    :class:`TabularEnv`; the registered spec truncates at 200 steps.
    """
    from hmdp.domains import jctnav

    domain = jctnav.make(
        seed,
        size,
        gamma,
        slip=slip,
        junction=junction,
        pass_reward=pass_reward,
        wrong_exit_reward=wrong_exit_reward,
    )
    return TabularEnv(domain.mdp_for(context), invalid_action=invalid_action, render_mode=render_mode)
