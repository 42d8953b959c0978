"""Hypothesis strategies for random tabular models (shared by every test module).

Sizes and structural switches are drawn by hypothesis; array contents come from a
``numpy`` generator seeded by a drawn integer (fast, reproducible, shrinks on the
sizes). Import what you need::

    from tests.strategies import mdps, proper_mdps, smdps, policies, start_vectors

- :func:`mdps`: discounted :class:`hmdp.TabularMDP` (sparse rows, optional terminal
  states and unavailable actions);
- :func:`proper_mdps`: gamma = 1 models with proper termination and strictly negative
  rewards (so every improper policy has value -inf and V* is finite);
- :func:`smdps`: :class:`hmdp.SMDP` in weight form with rows summing to less than 1
  (macro actions) and fixed terminal values;
- :func:`policies`: a deterministic (S,) or stochastic (S, A) policy for a model;
- :func:`start_vectors`: a start vector (S,), optionally signed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from hypothesis import strategies as st

from hmdp import SMDP, TabularMDP

__all__ = [
    "mdps",
    "policies",
    "proper_mdps",
    "random_masks",
    "random_rows",
    "smdps",
    "start_vectors",
]

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def random_masks(
    rng: np.random.Generator, S: int, A: int, terminal: bool, unavailable: bool
) -> tuple[np.ndarray, np.ndarray]:
    """``(terminal [S], available [S, A])``: some terminal states, every other state with an action."""
    term = np.zeros(S, dtype=bool)
    if terminal and S > 1:
        k = int(rng.integers(1, max(2, S // 3) + 1))
        term[rng.choice(S, size=min(k, S - 1), replace=False)] = True
    avail = np.ones((S, A), dtype=bool)
    if unavailable and A > 1:
        avail = rng.random((S, A)) < 0.7
        empty = ~avail.any(axis=1)
        avail[empty, rng.integers(0, A, size=int(empty.sum()))] = True
    return term, avail


def random_rows(rng: np.random.Generator, S: int, A: int, density: float) -> np.ndarray:
    """Dense (S*A, S) row-stochastic matrix with about ``density`` of entries non-zero (>= 1 per row)."""
    mask = rng.random((S * A, S)) < density
    mask[np.arange(S * A), rng.integers(0, S, size=S * A)] = True
    P = np.where(mask, rng.random((S * A, S)) + 0.05, 0.0)
    return P / P.sum(axis=1, keepdims=True)


@st.composite
def mdps(
    draw: Any,
    *,
    min_states: int = 1,
    max_states: int = 9,
    max_actions: int = 4,
    terminal: bool | None = None,
    unavailable: bool | None = None,
    gamma: Any = None,
) -> TabularMDP:
    """A random discounted TabularMDP (gamma in [0, 0.99] unless given)."""
    S = draw(st.integers(min_states, max_states))
    A = draw(st.integers(1, max_actions))
    has_term = draw(st.booleans()) if terminal is None else terminal
    has_unavail = draw(st.booleans()) if unavailable is None else unavailable
    g = draw(st.sampled_from([0.0, 0.5, 0.9, 0.99]) | st.floats(0.0, 0.99)) if gamma is None else gamma
    density = draw(st.sampled_from([0.1, 0.3, 1.0]))
    rng = np.random.default_rng(draw(seeds))
    term, avail = random_masks(rng, S, A, has_term, has_unavail)
    P = random_rows(rng, S, A, density)
    R = rng.normal(size=(S, A)) * draw(st.sampled_from([1.0, 10.0]))
    mats = [sp.csr_matrix(P[a::A]) for a in range(A)]
    return TabularMDP.from_arrays(mats, R, g, terminal=term, available=avail)


@st.composite
def proper_mdps(draw: Any, *, max_states: int = 9, max_actions: int = 4) -> TabularMDP:
    """A gamma = 1 TabularMDP with proper termination and rewards in [-2, -0.1].

    State 0 is terminal; in every other state the first available action moves to a
    lower-numbered state with probability >= 0.3, so a proper policy exists.
    """
    S = draw(st.integers(2, max_states))
    A = draw(st.integers(1, max_actions))
    rng = np.random.default_rng(draw(seeds))
    term, avail = random_masks(rng, S, A, draw(st.booleans()), draw(st.booleans()))
    term[0] = True
    term[-1] = False  # keep a non-terminal state
    P = random_rows(rng, S, A, draw(st.sampled_from([0.2, 0.5, 1.0]))).reshape(S, A, S)
    for s in range(1, S):
        a = int(np.flatnonzero(avail[s])[0])
        P[s, a] *= 0.7
        P[s, a, int(rng.integers(0, s))] += 0.3
    R = -rng.uniform(0.1, 2.0, size=(S, A))
    mats = [sp.csr_matrix(P[:, a, :]) for a in range(A)]
    return TabularMDP.from_arrays(mats, R, 1.0, terminal=term, available=avail)


@st.composite
def smdps(draw: Any, *, max_states: int = 9, max_actions: int = 4) -> SMDP:
    """A random SMDP: rows sum to a random total in (0, 0.99], terminal values set."""
    S = draw(st.integers(1, max_states))
    A = draw(st.integers(1, max_actions))
    rng = np.random.default_rng(draw(seeds))
    term, avail = random_masks(rng, S, A, draw(st.booleans()), draw(st.booleans()))
    W = random_rows(rng, S, A, draw(st.sampled_from([0.2, 0.5, 1.0])))
    W *= rng.uniform(0.05, 0.99, size=(S * A, 1))
    R = rng.normal(size=(S, A)) * 5
    tv = np.where(term, rng.normal(size=S) * 5, 0.0)
    return SMDP.from_arrays(sp.csr_matrix(W), R, terminal=term, terminal_values=tv, available=avail)


def _masks(model: TabularMDP | SMDP) -> tuple[np.ndarray, np.ndarray]:
    smdp = model.to_smdp() if isinstance(model, TabularMDP) else model
    return smdp.terminal, smdp.available


@st.composite
def policies(draw: Any, model: TabularMDP | SMDP, *, stochastic: bool | None = None) -> np.ndarray:
    """A valid policy for ``model``: (S,) action indices or (S, A) probabilities on available actions."""
    _, avail = _masks(model)
    S, A = avail.shape
    rng = np.random.default_rng(draw(seeds))
    stoch = draw(st.booleans()) if stochastic is None else stochastic
    if not stoch:
        pol = np.empty(S, dtype=np.int64)
        for s in range(S):
            pol[s] = rng.choice(np.flatnonzero(avail[s])) if avail[s].any() else 0
        return pol
    p = np.where(avail, rng.random((S, A)) + 1e-3, 0.0)
    if draw(st.booleans()):  # some deterministic rows
        det = rng.random(S) < 0.3
        keep = p.argmax(axis=1)
        p[det] = 0.0
        p[det, keep[det]] = 1.0
    sums = p.sum(axis=1, keepdims=True)
    p = np.where(sums > 0, p / np.where(sums > 0, sums, 1.0), 1.0 / A)
    return p


@st.composite
def start_vectors(draw: Any, n_states: int, *, signed: bool | None = None) -> np.ndarray:
    """A start vector (S,): a distribution, or a signed vector like CHIRL's nu_D."""
    rng = np.random.default_rng(draw(seeds))
    sgn = draw(st.booleans()) if signed is None else signed
    if sgn:
        return rng.normal(size=n_states) * 3
    x = rng.random(n_states)
    return x / x.sum()
