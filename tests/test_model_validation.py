"""Input validation of the model constructors: raw probabilities, reserved variable names,
empty and non-real arrays, table shapes.

Each bad input must end in one of hmdp's own errors naming what is wrong and where, never in
a foreign exception, a silent coercion (numpy's ``ComplexWarning``, parsed strings, raveled
shapes) or a model that differs from the one described.
"""

from __future__ import annotations

import re
import warnings
from fractions import Fraction

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmdp import SMDP, ConvergenceWarning, FactoredSpace, ModelError, ModelTypeError, SpaceError, TabularMDP
from hmdp._space import RESERVED_NAMES, State, Variable
from hmdp.solvers import soft_value_iteration, value_iteration
from tests.strategies import mdps, seeds
from tests.test_hostile_models import SPACE3, table  # a valid three-state table, columns replaceable

FAST = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def mdp_table(m: TabularMDP) -> dict[str, np.ndarray]:
    """The table (state, action, next_state, probability, reward) of ``m``'s kept entries."""
    T = m.transitions.tocoo()
    s, a = np.divmod(T.row.astype(np.int64), m.n_actions)
    return dict(
        state=s,
        action=a,
        next_state=T.col.astype(np.int64),
        probability=T.data.copy(),
        reward=m.rewards[s, a].copy(),
    )


def rebuild(m: TabularMDP, tab: dict[str, np.ndarray]) -> TabularMDP:
    return TabularMDP.from_table(
        m.space, m.actions, **tab, gamma=m.gamma, terminal=m.terminal, available=m.available
    )


def same_model(a: TabularMDP, b: TabularMDP) -> None:
    np.testing.assert_allclose(a.transitions.toarray(), b.transitions.toarray(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.rewards, b.rewards, rtol=1e-12, atol=1e-12)


# ---- 1. raw probabilities are checked before duplicates are summed --------------------------------
def test_from_step_refuses_a_negative_outcome_cancelled_by_a_duplicate():
    with pytest.raises(
        ModelError,
        match=r"step\(State\(x=0\), 'a'\): probability of next state 0 State\(x=0\) is -0\.5; "
        r"each outcome's probability must be finite and >= 0",
    ):
        TabularMDP.from_step(SPACE3, ["a"], lambda s, a: [(1.5, s, 0.0), (-0.5, s, 10.0)], 0.9)


def test_from_table_refuses_a_negative_entry_cancelled_by_a_duplicate():
    with pytest.raises(
        ModelError,
        match=r"from_table: probability of state 0 State\(x=0\), action 'a' to next state 0 "
        r"State\(x=0\) is -0\.5 \(entry 1\); each entry must be finite and >= 0",
    ):
        TabularMDP.from_table(
            SPACE3,
            ["a"],
            state=np.array([0, 0, 1, 2]),
            action=np.zeros(4, int),
            next_state=np.array([0, 0, 1, 2]),
            probability=np.array([1.5, -0.5, 1, 1]),
            reward=np.array([0, 10.0, 0, 0]),
            gamma=0.9,
        )


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_raw_probabilities_are_refused(bad):
    with pytest.raises(ModelError, match=rf"from_table: probability of state 1 .* is {bad!r} \(entry 1\)"):
        table(probability=np.array([1.0, bad, 1.0]))
    with pytest.raises(
        ModelError, match=rf"step\(State\(x=0\), 'a'\): probability of next state 1 .* is {bad!r}"
    ):
        TabularMDP.from_step(SPACE3, ["a"], lambda s, a: [(1.0, s, 0.0), (bad, 1, 0.0)], 0.9)


def test_constructor_and_smdp_see_the_raw_entries_of_a_coo_matrix():
    # scipy's COO -> CSR sums duplicates: [1.5, -0.5] on one coordinate would become 1.0
    coo = sp.coo_matrix(
        (np.array([1.5, -0.5, 1.0]), (np.array([0, 0, 1]), np.array([0, 0, 1]))), shape=(2, 2)
    )
    with pytest.raises(ModelError, match=r"state 0, action 'a0': transition probability to state 0 is -0\.5"):
        TabularMDP(coo, np.zeros((2, 1)), 0.9)
    with pytest.raises(ModelError, match=r"transition probability to state 0 is -0\.5"):
        TabularMDP.from_arrays([coo], np.zeros(2), 0.9)
    with pytest.raises(ModelError, match="weights must be finite and non-negative"):
        SMDP.from_arrays(coo * 0.9, np.zeros((2, 1)))
    # a bad entry in a terminal state's row is dropped with the row, as the constructor documents
    m = TabularMDP(coo, np.zeros((2, 1)), 0.9, terminal=np.array([True, False]))
    assert m.transitions.toarray().tolist() == [[0.0, 0.0], [0.0, 1.0]]
    # valid duplicates still sum
    ok = sp.coo_matrix(
        (np.array([0.25, 0.75, 1.0]), (np.array([0, 0, 1]), np.array([0, 0, 1]))), shape=(2, 2)
    )
    assert TabularMDP(ok, np.zeros((2, 1)), 0.9).transitions.toarray().tolist() == [[1.0, 0.0], [0.0, 1.0]]


def test_from_gymnasium_refuses_a_negative_entry_cancelled_by_a_duplicate():
    class Env:
        def __init__(self):
            self.P = {  # a gymnasium-style transition table
                0: {0: [(1.5, 1, 0.0, False), (-0.5, 1, 10.0, False)]},
                1: {0: [(1.0, 0, 0.0, False)]},
            }

    with pytest.raises(ModelError, match=r"env\.P\[0\]\[0\]: probability of next state 1 is -0\.5"):
        TabularMDP.from_gymnasium(Env(), 0.9)


@st.composite
def splits(draw, m: TabularMDP) -> tuple[np.ndarray, np.ndarray]:
    """For each table entry, a number of parts (1..3) and positive fractions summing to 1."""
    rng = np.random.default_rng(draw(seeds))
    n = m.transitions.nnz
    parts = rng.integers(1, 4, size=n)
    owner = np.repeat(np.arange(n), parts)
    w = rng.uniform(0.05, 1.0, size=owner.size)
    w /= np.bincount(owner, weights=w)[owner]
    return owner, w


@FAST
@given(data=st.data(), m=mdps(max_states=6, max_actions=3))
def test_any_split_into_duplicate_entries_gives_the_same_model(data, m):
    tab = mdp_table(m)
    owner, w = data.draw(splits(m))
    split = {k: v[owner] for k, v in tab.items()}
    split["probability"] = tab["probability"][owner] * w
    order = np.random.default_rng(data.draw(seeds)).permutation(owner.size)  # any order of the rows
    split = {k: v[order] for k, v in split.items()}
    same_model(rebuild(m, split), m)
    # the same split through from_step
    by_pair: dict[tuple[int, int], list[tuple[float, int, float]]] = {}
    for s, a, s2, p, r in zip(*(split[k] for k in tab), strict=True):
        by_pair.setdefault((int(s), int(a)), []).append((float(p), int(s2), float(r)))
    stepped = TabularMDP.from_step(
        m.space,
        m.actions,
        lambda st_, a: by_pair[(st_.index, m.action_index(a))],
        m.gamma,
        terminal=m.terminal,
        available=m.available,
    )
    same_model(stepped, m)


@FAST
@given(data=st.data(), m=mdps(max_states=6, max_actions=3), excess=st.floats(1e-6, 5.0))
def test_any_negative_raw_entry_is_refused_even_when_the_merged_sum_is_valid(data, m, excess):
    tab = mdp_table(m)
    k = data.draw(st.integers(0, tab["probability"].size - 1))
    # entry k becomes two entries on the same (s, a, s'): p + excess and -excess (sum p)
    bad = {key: np.append(v, v[k]) for key, v in tab.items()}
    bad["probability"][k] += excess
    bad["probability"][-1] = -excess
    s, a, s2 = (int(bad[c][k]) for c in ("state", "action", "next_state"))
    with pytest.raises(
        ModelError,
        match=rf"from_table: probability of state {s} .*action "
        rf"'{m.actions[a]}' to next state {s2} .*is -.* \(entry {tab['probability'].size}\)",
    ):
        rebuild(m, bad)
    by_pair: dict[tuple[int, int], list[tuple[float, int, float]]] = {}
    for row in zip(*(bad[c] for c in tab), strict=True):
        by_pair.setdefault((int(row[0]), int(row[1])), []).append((float(row[3]), int(row[2]), float(row[4])))
    with pytest.raises(ModelError, match=rf"probability of next state {s2} .*is -"):
        TabularMDP.from_step(
            m.space,
            m.actions,
            lambda st_, a_: by_pair.get((st_.index, m.action_index(a_)), []),
            m.gamma,
            terminal=m.terminal,
            available=m.available,
        )


# ---- 2. variable names that State's own attributes would shadow --------------------------------
@pytest.mark.parametrize("name", sorted(RESERVED_NAMES))
def test_every_state_attribute_is_a_reserved_variable_name(name):
    assert name.isidentifier()
    with pytest.raises(SpaceError, match=rf"variable name '{name}' is reserved: State has an attribute"):
        FactoredSpace([("x", 3), (name, ["p", "q"])])
    with pytest.raises(SpaceError, match="reserved names: as_dict, index, replace, space, _space, _values"):
        FactoredSpace([Variable(name, 2)])


def test_reserved_names_come_from_the_state_class():
    assert set(dir(State)) <= RESERVED_NAMES
    assert {"index", "space", "replace", "as_dict", "_space", "_values", "__len__"} <= RESERVED_NAMES


@pytest.mark.parametrize("name", ["idx", "spaces", "values", "_x", "row", "state"])
def test_other_names_are_read_as_variables(name):
    space = FactoredSpace([("x", 3), (name, ["p", "q"])])
    s = space.make(1, "q")
    assert getattr(s, name) == "q"
    assert s.index == 3


def test_predicate_on_a_reserved_name_cannot_silently_miss():
    # the QA repro: terminal=lambda s: s.index == "q" matched no state at all
    with pytest.raises(SpaceError, match="'index' is reserved"):
        FactoredSpace([("x", 3), ("index", ["p", "q"])])


# ---- 3. an empty dense P ---------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(0, 0, 0), (0, 3, 3)])
def test_empty_dense_p_is_a_model_error(shape):
    with pytest.raises(
        ModelError,
        match="P is empty: need at least one action; got dense P of shape " + re.escape(str(shape)),
    ):
        TabularMDP.from_arrays(np.zeros(shape), np.zeros((shape[1], 0)), 0.9)


# ---- 4. step() results, non-real arrays, table shapes -------------------------------------------
def test_step_returning_none_is_a_model_type_error():
    with pytest.raises(
        ModelTypeError,
        match=r"step\(State\(x=0\), 'a'\) must return an iterable of \(probability, next_state, reward\); "
        r"got None",
    ):
        TabularMDP.from_step(SPACE3, ["a"], lambda s, a: None, 0.9)


@pytest.mark.parametrize(
    ("outcome", "match"),
    [
        (("1.0", 0, 0.0), r"probability must be a real number; got '1\.0' \(str\)"),
        ((1.0 + 0j, 0, 0.0), r"probability must be a real number; got \(1\+0j\) \(complex\)"),
        ((np.complex128(1.0), 0, 0.0), r"probability must be a real number"),
        ((None, 0, 0.0), r"probability must be a real number; got None \(NoneType\)"),
        ((1.0, 0, "-1"), r"reward must be a real number; got '-1' \(str\)"),
        ((1.0, 0, 2j), r"reward must be a real number; got 2j \(complex\)"),
    ],
)
def test_step_outcomes_must_be_real_numbers(outcome, match):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning on the way
        with pytest.raises(ModelTypeError, match=r"step\(State\(x=0\), 'a'\): " + match):
            TabularMDP.from_step(SPACE3, ["a"], lambda s, a: [outcome], 0.9)


def test_step_accepts_numpy_and_fraction_numbers():
    m = TabularMDP.from_step(
        SPACE3,
        ["a"],
        lambda s, a: [(np.float32(0.5), s, Fraction(1, 2)), (Fraction(1, 2), 0, np.int64(1))],
        0.9,
    )
    assert m.rewards[1, 0] == pytest.approx(0.75)


P2 = np.array([[[0.9, 0.1], [0.0, 1.0]], [[0.2, 0.8], [0.5, 0.5]]])
R2 = np.array([[1.0, 0.0], [0.0, 2.0]])
T2 = TabularMDP.from_arrays(P2, R2, 0.9).transitions.toarray()


@pytest.mark.parametrize(
    ("build", "what"),
    [
        (lambda c: TabularMDP.from_arrays(P2 + c, R2, 0.9), "P"),
        (lambda c: TabularMDP.from_arrays(list(P2 + c), R2, 0.9), r"P\[0\]"),
        (lambda c: TabularMDP.from_arrays(P2, R2 + c, 0.9), "R"),
        (lambda c: TabularMDP.from_arrays(P2, np.zeros((2, 2, 2)) + c, 0.9), "R"),
        (lambda c: TabularMDP(T2 + c, R2, 0.9), "transitions"),
        (lambda c: TabularMDP(sp.csr_matrix(T2 + c), R2, 0.9), "transitions"),
        (lambda c: TabularMDP(T2, R2 + c, 0.9), "rewards"),
        (lambda c: TabularMDP(T2, R2, 0.9, initial=np.full(2, 0.5) + c), "initial"),
        (lambda c: TabularMDP(T2, R2, 0.9).replace(rewards=R2 + c), "rewards"),
        (lambda c: table(probability=np.ones(3) + c), "from_table: probability"),
        (lambda c: table(reward=np.ones(3) + c), "from_table: reward"),
        (lambda c: SMDP.from_arrays(T2 * 0.9 + c, R2), "weights"),
        (lambda c: SMDP.from_arrays(sp.csr_matrix(T2 * 0.9 + c), R2), "weights"),
        (lambda c: SMDP.from_arrays(T2 * 0.9, R2 + c), "rewards"),
        (lambda c: SMDP.from_arrays(T2 * 0.9, R2, terminal_values=np.zeros(2) + c), "terminal_values"),
        (lambda c: TabularMDP(T2, R2, 0.9).to_smdp().replace(rewards=R2 + c), "SMDP rewards"),
    ],
)
@pytest.mark.parametrize("imag", [0.3j, 0j])
def test_complex_arrays_are_refused_not_truncated(build, what, imag):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's ComplexWarning would mean a silent truncation
        with pytest.raises(ModelTypeError, match=rf"^{what} must hold real numbers; got dtype complex128"):
            build(imag)


def test_smdp_constructor_refuses_complex_rewards():
    m = TabularMDP(T2, R2, 0.9).to_smdp()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ModelTypeError, match="SMDP rewards must hold real numbers; got dtype complex128"):
            SMDP(m.indptr, m.indices, m.weights, m.rewards + 0j, m.terminal, m.terminal_values, m.available)


@pytest.mark.parametrize(
    ("column", "values", "match"),
    [
        (
            "probability",
            np.array(["1", "1", "1"]),
            r"from_table: probability must hold real numbers; got dtype <U1",
        ),
        (
            "reward",
            np.array([b"1", b"1", b"1"]),
            r"from_table: reward must hold real numbers; got dtype \|S1",
        ),
        ("probability", ["1", 1.0, 1.0], r"from_table: probability must hold real numbers; got dtype <U"),
        (
            "probability",
            np.array([1.0, None, 1.0], dtype=object),
            r"from_table: probability must hold real numbers; entry 1 is None \(NoneType\)",
        ),
        (
            "reward",
            np.array([1.0, 2.0, "3"], dtype=object),
            r"from_table: reward must hold real numbers; entry 2 is '3' \(str\)",
        ),
    ],
)
def test_non_numeric_table_columns_are_refused(column, values, match):
    with pytest.raises(ModelTypeError, match=match):
        table(**{column: values})


def test_numeric_object_and_bool_columns_convert_as_the_constructor_does():
    ref = table()
    same_model(table(probability=np.array([1, Fraction(1), 1.0], dtype=object)), ref)
    same_model(table(probability=np.ones(3, dtype=bool), reward=np.ones(3, dtype=int)), ref)
    # the constructor: bools and integers are numbers; strings and None are not
    same_model(TabularMDP(ref.transitions.astype(bool), np.ones((3, 1), dtype=bool), 0.9), ref)
    with pytest.raises(ModelTypeError, match="rewards must hold real numbers; got dtype <U1"):
        TabularMDP(ref.transitions, np.array([["1"], ["1"], ["1"]]), 0.9)
    with pytest.raises(ModelTypeError, match=r"transitions must hold real numbers; entry \(1, 1\) is None"):
        TabularMDP(np.array([[0, 1, 0], [0, None, 1], [1, 0, 0]], dtype=object), np.ones((3, 1)), 0.9)


@pytest.mark.parametrize("column", ["state", "action", "next_state", "probability", "reward"])
@pytest.mark.parametrize("shape", [(1, 3), (3, 1), ()])
def test_table_columns_must_be_one_dimensional(column, shape):
    good = table()
    args = mdp_table(good)
    value = args[column][0] if shape == () else args[column].reshape(shape)
    with pytest.raises(
        ModelError,
        match=rf"from_table: {column} must be 1-D, shape \(n,\); got shape {re.escape(str(shape))}",
    ):
        TabularMDP.from_table(SPACE3, ["go"], **{**args, column: value}, gamma=0.9)


def test_table_columns_of_one_dimension_and_one_length_still_build():
    with pytest.raises(ModelError, match="from_table: reward has 2 entries, state has 3"):
        table(reward=np.ones(2))
    assert table(state=[0, 1, 2], next_state=(1, 2, 0), probability=[1, 1, 1]).n_states == 3


# ---- 4b. an SMDP whose rows all weigh 1, with no terminal state --------------------------------
W_ONE = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])  # (S*A, S) = (4, 2), every row 1


def test_undiscounted_smdp_without_terminal_states_is_kept_for_finite_horizon_solves():
    # not refused at construction: the finite-horizon, undiscounted setting (benchmarks/irl.py's
    # weight form) is exactly this model; infinite-horizon solves on it report non-convergence
    built = SMDP.from_arrays(sp.csr_matrix(W_ONE), R2)
    for m in (built, built.copy()):  # from_arrays, and the constructor (copy() goes through it)
        assert m.max_discount() == 1.0
        res = soft_value_iteration(m, horizon=4)
        assert res.values.shape == (4, 2) and np.isfinite(res.values).all()
        with pytest.warns(ConvergenceWarning):
            assert not value_iteration(m, max_iter=50).converged
