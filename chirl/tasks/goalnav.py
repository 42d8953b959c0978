"""GoalNav as an IRL task (the CHIRL paper, section 4.3.1): one context variable, the destination.

The robot navigates the 5 x 5 Taxi map (moves 0.8 / 0.1 / 0.1) to the destination it is given,
R, G, Y or B. The true reward is +5 on reaching the destination, 0 elsewhere.

Leak-free by construction (:mod:`chirl.tasks._base`): every destination shares one model, the
25 cells with an episode ending at *any* landmark (:func:`hmdp.domains.goalnav.view` with
``episode_end="landmark"``), so only the reward tells the destinations apart; arriving at
another landmark ends the episode with nothing. In the learners' model the four landmarks are
absorbing states with learned rewards of their own. Features: the one-hot cell (25 columns).
The flat learners see the same model with the destination appended to their input (it is the
instruction of the episode, so it is known at planning time): on GoalNav the flat and the
hierarchical pipelines differ only in the reward network, as the paper notes ("a very simple
context hierarchy with only one level").

Scores: EVD averaged over the destinations, each from the uniform start over the 21 non-landmark
cells; success: the episode ends at its destination within the step cap. The uniform random
policy ends at the right landmark about a quarter of the time.
"""

from __future__ import annotations

import numpy as np

from chirl._hierarchy import Context, ContextHierarchy
from chirl.tasks._base import MAX_STEPS, SharedModelTask, check_count

__all__ = ["GoalNavTask"]


class GoalNavTask(SharedModelTask):
    """GoalNav: contexts ``destination`` in (R, G, Y, B), one shared 25-cell model (module docstring).

    Parameters
    ----------
    size : int
        Grid side (5 in the paper).
    slip : float
        Probability of a perpendicular move (0.2: the paper's 0.8 / 0.1 / 0.1).
    gamma : float
        Discount.
    max_steps : int
        Step cap of an episode.
    """

    name = "goalnav"

    def __init__(
        self, size: int = 5, *, slip: float = 0.2, gamma: float = 0.95, max_steps: int = MAX_STEPS
    ) -> None:
        super().__init__()
        from hmdp.domains import goalnav

        self.domain = goalnav.make(gamma=gamma, size=size, slip=slip, episode_end="landmark")
        self.views = goalnav.views(gamma=gamma, size=size, slip=slip, episode_end="landmark")
        self.destinations = tuple(self.views)
        self.hierarchy = ContextHierarchy({"destination": list(self.destinations)})
        self.max_steps = check_count(max_steps, "max_steps")
        first = next(iter(self.views.values()))
        self._model = first.mdp
        self._features = np.asarray(first.features, dtype=np.float64)
        self._contexts = [self.context_of(d) for d in self.destinations]
        self._reward = np.stack([np.asarray(v.state_reward, dtype=np.float64) for v in self.views.values()])
        self._initial = np.broadcast_to(self._model.initial, self._reward.shape).copy()
        self._success = self._model.terminal[None, :] & (self._reward > 0)

    def context_of(self, destination: str) -> Context:
        """Return the context of a destination."""
        return self.hierarchy.context([("destination", destination)])

    def _expert_policies(self) -> np.ndarray:
        from hmdp.solvers import value_iteration

        # each view's own model pays the +5 on arrival at its destination and ends at any landmark
        return np.stack(
            [
                np.asarray(value_iteration(v.mdp, tol=1e-12, n_threads=1).policy, dtype=np.int64)
                for v in self.views.values()
            ]
        )
