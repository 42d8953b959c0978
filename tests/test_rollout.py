"""hmdp.execution.sample_successors and rollouts: the one flat sampler of successors and episodes."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmdp import ModelError, ModelTypeError, TabularMDP
from hmdp.execution import Rollouts, rollouts, sample_successors
from tests.strategies import mdps, policies, random_rows

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _sparse_model(seed: int, S: int = 12, A: int = 3, density: float = 0.3) -> sp.csr_matrix:
    P = random_rows(np.random.default_rng(seed), S, A, density)
    return sp.csr_matrix(P)


def _chain(n: int = 6, slip: float = 0.2) -> TabularMDP:
    """States 0 .. n-1 on a line, actions (left, right) that slip back with ``slip``; n-1 terminal."""
    P = np.zeros((2, n, n))
    for s in range(n):
        for a, d in ((0, -1), (1, 1)):
            P[a, s, min(max(s + d, 0), n - 1)] += 1.0 - slip
            P[a, s, min(max(s - d, 0), n - 1)] += slip
    term = np.zeros(n, dtype=bool)
    term[-1] = True
    return TabularMDP.from_arrays(P, np.zeros((n, 2)), 0.9, terminal=term)


# ---- sample_successors -------------------------------------------------------------------
def test_empirical_frequencies_match_the_row_probabilities() -> None:
    T = _sparse_model(0)
    rng = np.random.default_rng(1)
    n = 200_000
    for row in (0, 7, 20, T.shape[0] - 1):
        nxt = sample_successors(T, np.full(n, row), rng.random(n))
        freq = np.bincount(nxt, minlength=T.shape[1]) / n
        want = T.getrow(row).toarray().ravel()
        assert np.abs(freq - want).max() < 0.01
        # chi-square over the row's successors (df = m - 1; 5 sigma above the mean df)
        m = T.indptr[row + 1] - T.indptr[row]
        cols = T.indices[T.indptr[row] : T.indptr[row + 1]]
        chi2 = float((((freq[cols] - want[cols]) * n) ** 2 / (want[cols] * n)).sum())
        assert chi2 < (m - 1) + 5 * np.sqrt(2 * max(m - 1, 1))


def test_one_row_is_the_categorical_rule_and_independent_of_the_batch() -> None:
    T = _sparse_model(2)
    rng = np.random.default_rng(3)
    rows = rng.integers(0, T.shape[0], size=500)
    u = rng.random(500)
    batch = sample_successors(T, rows, u)
    for r, ui, got in zip(rows, u, batch, strict=True):
        lo, hi = T.indptr[r], T.indptr[r + 1]
        p = T.data[lo:hi]
        k = min(int(np.searchsorted(np.cumsum(p), ui * np.cumsum(p)[-1], side="right")), hi - lo - 1)
        assert got == T.indices[lo + k]
        assert sample_successors(T, np.array([r]), np.array([ui]))[0] == got
    assert batch.dtype == np.int64 and batch.shape == (500,)
    assert sample_successors(T, np.zeros(0, dtype=np.int64), np.zeros(0)).shape == (0,)


def test_rows_off_one_and_zero_entries_are_handled() -> None:
    # row 0 sums to 1 - 1e-9, row 1 to 1 + 1e-9, row 2 has explicit zeros first and last
    data = np.array([0.3, 0.7 - 1e-9, 0.5, 0.5 + 1e-9, 0.0, 0.4, 0.6, 0.0])
    indices = np.array([0, 2, 1, 3, 0, 1, 2, 3])
    T = sp.csr_matrix((data, indices, np.array([0, 2, 4, 8])), shape=(3, 4))
    assert T.nnz == 8  # the explicit zeros are stored
    top = np.nextafter(1.0, 0.0)
    got = sample_successors(T, np.array([0, 0, 1, 1, 2, 2, 2]), np.array([0.0, top, 0.0, top, 0.0, 0.5, top]))
    assert got.tolist() == [0, 2, 1, 3, 1, 2, 2]
    rng = np.random.default_rng(4)
    many = sample_successors(T, np.full(50_000, 2), rng.random(50_000))
    assert set(np.unique(many).tolist()) == {1, 2}
    assert abs(float(np.mean(many == 1)) - 0.4) < 0.01


@SETTINGS
@given(model=mdps(), seed=st.integers(0, 2**32 - 1))
def test_every_sampled_successor_has_positive_probability(model: TabularMDP, seed: int) -> None:
    T = model.transitions
    live = np.flatnonzero(np.diff(T.indptr) > 0)
    rng = np.random.default_rng(seed)
    rows = rng.choice(live, size=300)
    u = np.concatenate([rng.random(298), [0.0, np.nextafter(1.0, 0.0)]])
    nxt = sample_successors(T, rows, u)
    assert (np.asarray(T[rows, nxt]).ravel() > 0).all()


def test_sample_successors_rejects_bad_input() -> None:
    T = _chain().transitions
    with pytest.raises(ModelTypeError, match="CSR"):
        sample_successors(T.toarray(), np.array([0]), np.array([0.5]))  # type: ignore[arg-type]  # dense on purpose
    with pytest.raises(ModelTypeError, match="rows must be an integer array"):
        sample_successors(T, np.array([0.0]), np.array([0.5]))
    with pytest.raises(ModelTypeError, match="u must be a float array"):
        sample_successors(T, np.array([0]), np.array([0]))
    with pytest.raises(ModelError, match=r"u must have the shape of rows \(2,\)"):
        sample_successors(T, np.array([0, 1]), np.array([0.5]))
    with pytest.raises(ModelError, match=r"rows must be in \[0, 12\); got row 12"):
        sample_successors(T, np.array([0, 12]), np.array([0.5, 0.5]))
    with pytest.raises(ModelError, match=r"u must hold uniforms in \[0, 1\); got u\[1\] = 1.0"):
        sample_successors(T, np.array([0, 1]), np.array([0.5, 1.0]))
    with pytest.raises(ModelError, match=r"row 10 of transitions .* is empty"):
        sample_successors(T, np.array([10]), np.array([0.5]))  # state 5 is terminal
    bad = sp.csr_matrix((np.array([0.5, -0.5]), np.array([0, 1]), np.array([0, 2])), shape=(1, 2))
    with pytest.raises(ModelError, match=r"row 0 of transitions .* negative or non-finite"):
        sample_successors(bad, np.array([0]), np.array([0.5]))


# ---- rollouts ----------------------------------------------------------------------------
def test_deterministic_policy_is_followed_until_a_terminal_state() -> None:
    mdp = _chain()
    right = np.ones(mdp.n_states, dtype=np.int64)
    ro = rollouts(mdp, right, np.zeros(200, dtype=np.int64), rng=0, max_steps=1000)
    assert isinstance(ro, Rollouts) and ro.n_episodes == 200
    assert ro.ended.all()
    T = mdp.transitions
    for s, a in zip(ro.states, ro.actions, strict=True):
        assert s.dtype == np.int64 and a.dtype == np.int64 and s.shape == (a.shape[0] + 1,)
        assert (a == 1).all()
        assert s[-1] == mdp.n_states - 1 and not mdp.terminal[s[:-1]].any()
        assert (np.asarray(T[s[:-1] * mdp.n_actions + a, s[1:]]).ravel() > 0).all()
    # a start where the episode ends has no step
    done = rollouts(mdp, right, np.array([5, 0]), rng=0)
    assert (
        done.states[0].tolist() == [5] and done.actions[0].size == 0 and done.ended.tolist() == [True, True]
    )


@SETTINGS
@given(data=st.data(), model=mdps(terminal=True))
def test_random_policies_follow_the_model(data: st.DataObject, model: TabularMDP) -> None:
    pol = data.draw(policies(model, stochastic=False))
    starts = np.flatnonzero(~model.terminal)
    ro = rollouts(model, pol, np.repeat(starts, 3), rng=data.draw(st.integers(0, 99)), max_steps=30)
    T, A = model.transitions, model.n_actions
    for s, a, end in zip(ro.states, ro.actions, ro.ended, strict=True):
        assert (a == pol[s[:-1]]).all()
        assert not model.terminal[s[:-1]].any()
        assert end == model.terminal[s[-1]]
        assert end or a.size == 30
        if a.size:
            assert (np.asarray(T[s[:-1] * A + a, s[1:]]).ravel() > 0).all()


def test_stochastic_policy_action_frequencies_at_the_start() -> None:
    mdp = _chain()
    pi = np.tile([0.3, 0.7], (mdp.n_states, 1))
    n = 100_000
    ro = rollouts(mdp, pi, np.full(n, 2), rng=5, max_steps=1)
    first = np.array([a[0] for a in ro.actions])
    assert abs(float(np.mean(first == 1)) - 0.7) < 0.01
    # (K, S, A) with which: a deterministic row of probabilities is always taken
    pis = np.stack([pi, np.tile([1.0, 0.0], (mdp.n_states, 1))])
    which = np.array([0, 1] * 500)
    ro2 = rollouts(mdp, pis, np.full(1000, 2), which, rng=6, max_steps=5)
    assert all((a == 0).all() for a, k in zip(ro2.actions, which, strict=True) if k == 1)
    assert any((a == 1).any() for a, k in zip(ro2.actions, which, strict=True) if k == 0)


def test_per_policy_terminal_masks() -> None:
    mdp = _chain()
    right = np.ones((2, mdp.n_states), dtype=np.int64)
    term = np.zeros((2, mdp.n_states), dtype=bool)
    term[1, 3] = True  # policy 1's episodes also end in state 3
    ro = rollouts(mdp, right, np.zeros(100, dtype=np.int64), np.repeat([0, 1], 50), rng=1, terminal=term)
    assert ro.ended.all()
    assert {int(s[-1]) for s in ro.states[:50]} == {5}
    assert {int(s[-1]) for s in ro.states[50:]} == {3}
    assert not any(3 in s[:-1].tolist() for s in ro.states[50:])


def test_max_steps_is_respected_and_seeded() -> None:
    mdp = _chain(slip=0.4)
    left = np.zeros(mdp.n_states, dtype=np.int64)  # drifts right only by slipping
    ro = rollouts(mdp, left, np.zeros(300, dtype=np.int64), rng=2, max_steps=7)
    assert max(a.size for a in ro.actions) == 7
    assert all(a.size == 7 or end for a, end in zip(ro.actions, ro.ended, strict=True))
    assert not ro.ended.all()
    zero = rollouts(mdp, left, np.array([0, 1]), rng=2, max_steps=0)
    assert [s.tolist() for s in zero.states] == [[0], [1]] and not zero.ended.any()
    again = rollouts(mdp, left, np.zeros(300, dtype=np.int64), rng=np.random.default_rng(2), max_steps=7)
    assert all(np.array_equal(x, y) for x, y in zip(ro.states, again.states, strict=True))
    other = rollouts(mdp, left, np.zeros(300, dtype=np.int64), rng=3, max_steps=7)
    assert not all(np.array_equal(x, y) for x, y in zip(ro.states, other.states, strict=True))


def test_rollouts_reject_bad_input() -> None:
    mdp = _chain()
    S = mdp.n_states
    det = np.ones(S, dtype=np.int64)
    starts = np.zeros(3, dtype=np.int64)
    with pytest.raises(ModelTypeError, match=r"mdp must be a hmdp\.TabularMDP"):
        rollouts(mdp.transitions, det, starts)  # type: ignore[arg-type]  # the wrong kind on purpose
    with pytest.raises(
        ModelError, match=r"policies of actions must have shape \(S,\) or \(K, S\) with S = 6"
    ):
        rollouts(mdp, np.ones(S + 1, dtype=np.int64), starts)
    with pytest.raises(ModelError, match=r"policies of probabilities must have shape"):
        rollouts(mdp, np.full((S, 3), 1 / 3), starts)
    with pytest.raises(ModelTypeError, match="policies must be an int array"):
        rollouts(mdp, np.ones(S, dtype=bool), starts)
    with pytest.raises(
        ModelError, match=r"policies: policy 0 takes action 2 in state 1; actions are 0 \.\. 1"
    ):
        rollouts(mdp, np.array([1, 2, 1, 1, 1, 1]), starts)
    with pytest.raises(ModelError, match=r"probabilities of policy 0 in state 0 sum to 0\.75, not 1"):
        rollouts(mdp, np.tile([0.25, 0.5], (S, 1)), starts)
    with pytest.raises(ModelError, match=r"policy 0 has probability -0\.5 for action 0 in state 0"):
        rollouts(mdp, np.tile([-0.5, 1.5], (S, 1)), starts)
    with pytest.raises(ModelError, match=r"starts must be state indices in \[0, 6\); got 6"):
        rollouts(mdp, det, np.array([0, 6]))
    with pytest.raises(ModelError, match=r"which must be policy indices in \[0, 1\); got 1"):
        rollouts(mdp, det, starts, np.array([0, 0, 1]))
    with pytest.raises(ModelError, match=r"which must have the shape of starts"):
        rollouts(mdp, det, starts, np.array([0, 0]))
    with pytest.raises(ModelTypeError, match="rng must be an int"):
        rollouts(mdp, det, starts, rng="x")  # type: ignore[arg-type]  # the wrong kind on purpose
    with pytest.raises(ModelError, match="max_steps must be >= 0"):
        rollouts(mdp, det, starts, max_steps=-1)
    with pytest.raises(ModelError, match=r"terminal must have shape \(S,\) or \(K, S\)"):
        rollouts(mdp, det, starts, terminal=np.zeros(S + 1, dtype=bool))
    # unavailable actions: a deterministic choice at a visited state, or probability mass
    P = np.stack([np.eye(3), np.roll(np.eye(3), 1, axis=1)])
    avail = np.array([[True, True], [True, False], [True, True]])
    m2 = TabularMDP.from_arrays(P, np.zeros((3, 2)), 0.9, available=avail)
    with pytest.raises(ModelError, match=r"takes action 1 \('a1'\) in state 1, where it is not available"):
        rollouts(m2, np.ones(3, dtype=np.int64), np.array([0]), max_steps=3)
    with pytest.raises(
        ModelError, match=r"gives probability 0\.5 to action 1 in state 1, where it is not available"
    ):
        rollouts(m2, np.full((3, 2), 0.5), np.array([0]))
