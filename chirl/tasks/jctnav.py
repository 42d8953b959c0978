"""JctNav as an IRL task (the CHIRL paper, section 4.3.2): contexts rule (RS, LS) -> intention (ST, TL, TR).

Every context shares the one model of :func:`hmdp.domains.jctnav.make` (the junction drawn by the
map seed; every episode ends on leaving the map), with the true reward of
:meth:`hmdp.domains.jctnav.JctNavDomain.reward`, which makes failing to take the intended exit cost
more than any success. In the learners' model the border cells are absorbing states with learned
rewards of their own. Features: the 36 one-hot columns of the domain (lane label, local 3 x 3 road
map). The rule and the intention are the instruction of an episode, known at planning time; the
flat learners read them as input columns.

Scores: EVD averaged over the six contexts, each from its own start (the entry lanes of its rule);
success: the episode leaves the map through the intended exit in a correct lane within the step cap.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from chirl._hierarchy import Context, ContextHierarchy
from chirl.tasks._base import MAX_STEPS, SharedModelTask, check_count

__all__ = ["PASS_REWARD", "WRONG_EXIT_REWARD", "JctNavTask"]

#: the intended exit in a correct lane (the paper's +1 is worth 0.95^T ~ 0.3 at the start, less than
#: one step in a wrong lane, so a policy that never leaves scored better than most that do)
PASS_REWARD = 20.0
#: every other way of leaving the map (another arm, or off the road)
WRONG_EXIT_REWARD = -10.0


class JctNavTask(SharedModelTask):
    """JctNav (module docstring).

    Parameters
    ----------
    seed : int
        Places the junction (a repeat of a sweep draws its own map: ``map_seed``).
    size : int
        Grid side (32 in the paper).
    slip : float
        Probability that a move veers 45 degrees.
    gamma : float
        Discount.
    max_steps : int
        Step cap of an episode.
    """

    name = "jctnav"
    hyperparameters: ClassVar[dict[str, float]] = {"lr": 5e-2, "l1": 2.0, "l2": 0.8, "epochs": 500}

    def __init__(
        self,
        seed: int = 0,
        size: int = 32,
        *,
        slip: float = 0.1,
        gamma: float = 0.95,
        max_steps: int = MAX_STEPS,
    ) -> None:
        super().__init__()
        from hmdp.domains import jctnav

        d = jctnav.make(
            seed=seed,
            size=size,
            gamma=gamma,
            slip=slip,
            pass_reward=PASS_REWARD,
            wrong_exit_reward=WRONG_EXIT_REWARD,
        )
        self.domain = d
        self.hierarchy = ContextHierarchy(dict(d.context_variables), list(d.context_edges))
        self.max_steps = check_count(max_steps, "max_steps")
        K = len(d.contexts)
        self._model = d.mdp
        self._features = np.asarray(d.features, dtype=np.float64)
        self._contexts = [self.context_of(k) for k in range(K)]
        self._reward = np.stack([d.reward(k) for k in range(K)])
        self._initial = np.stack([d.initial(k) for k in range(K)])
        self._success = np.stack([d.pass_cells(k) for k in range(K)])

    def context_of(self, k: int) -> Context:
        """Return the hierarchy context of the domain's context ``k``."""
        rule, intention = self.domain.contexts[k]
        return self.hierarchy.context([("rule", rule), ("intention", intention)])

    def _expert_policies(self) -> np.ndarray:
        return np.stack([self.domain.expert(k).policy for k in range(len(self.domain.contexts))])
