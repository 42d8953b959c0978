"""Any :class:`~hmdp.TabularMDP` as a gymnasium environment.

``make_env(mdp)`` returns a :class:`TabularEnv`, a ``gymnasium.Env`` with
``Discrete(S)`` observations (state indices) and ``Discrete(A)`` actions, so RL
baselines and :func:`hmdp.execution.execute` (``env=...``) run on our own domains at
any size::

    from hmdp.envs import make_env
    env = make_env(taxi.make(size=10).mdp, max_episode_steps=200)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

gymnasium is an optional extra (``pip install hmdp-chirl[gym]``): this module imports
without it and loads it on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from hmdp._mdp import TabularMDP

if TYPE_CHECKING:
    from hmdp._gym_env import TabularEnv

__all__ = ["TabularEnv", "make_env"]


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


def __getattr__(name: str) -> Any:
    if name == "TabularEnv":
        return _gym_module().TabularEnv
    raise AttributeError(f"module 'hmdp.envs' has no attribute {name!r}")
