"""Ended copies: gymnasium's "done per transition" in a model whose terminal states end episodes.

gymnasium marks ``done`` on a *transition*, so a state entered by a done transition keeps a
value of its own (:mod:`hmdp.envs`, Done per transition). A model of ours says the same by
doubling its space with a first variable ``episode`` in ``("running", "ended")``: state
``s < S`` is the original state, ``S + s`` its terminal copy, and a done transition into
``s'`` enters ``S + s'`` instead. Both :func:`hmdp.envs.from_gymnasium` and
``hmdp.domains.taxi.make_mdp(ended_copies=True)`` build this layout.
"""

from __future__ import annotations

import numpy as np

from hmdp._space import FactoredSpace

__all__ = ["EPISODE", "EPISODE_VALUES", "ended_layout"]

#: name and values of the variable put first when a model gets ended copies
EPISODE = "episode"
EPISODE_VALUES: tuple[str, str] = ("running", "ended")


def ended_layout(
    space: FactoredSpace, next_state: np.ndarray, done: np.ndarray, terminal: np.ndarray
) -> tuple[FactoredSpace, np.ndarray, np.ndarray]:
    """Return the doubled space, redirected next states and terminal mask of a model with ended copies.

    Parameters
    ----------
    space : FactoredSpace
        The original space (``S`` states).
    next_state : int array, shape (n,)
        Next state of each transition entry, in ``0 .. S-1``.
    done : bool array, shape (n,)
        Whether the entry ends the episode (it then enters the terminal copy of its next state).
    terminal : bool array, shape (S,)
        The original states that stay terminal as they are.

    Returns
    -------
    (FactoredSpace, int64 array (n,), bool array (2 S,))
        The space with ``episode`` first (index ``S + s`` is the copy of ``s``), the next states
        with done entries moved to the copies, and the terminal mask (``terminal``, then every
        copy).
    """
    S = space.size
    big = FactoredSpace([(EPISODE, EPISODE_VALUES), *((v.name, v.values) for v in space.variables)])
    nxt = np.asarray(next_state, dtype=np.int64)
    cols = np.where(np.asarray(done, dtype=bool), nxt + S, nxt)
    term = np.concatenate([np.asarray(terminal, dtype=bool), np.ones(S, dtype=bool)])
    return big, cols, term
