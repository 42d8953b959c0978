"""FactoredSpace, State, Variable: index order, vectorized encode/decode, validation messages."""

from __future__ import annotations

import copy
import itertools
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmdp import FactoredSpace, ModelTypeError, SpaceError, State, Variable

TAXI_VARS = [
    ("row", 5),
    ("col", 5),
    ("passenger", ["R", "G", "Y", "B", "taxi"]),
    ("destination", ["R", "G", "Y", "B"]),
]


@pytest.fixture
def taxi_space() -> FactoredSpace:
    return FactoredSpace(TAXI_VARS)


# ---- index order ---------------------------------------------------------------------------------
def test_taxi_index_is_gymnasiums_encoding(taxi_space):
    assert taxi_space.size == 500 and len(taxi_space) == 500
    assert taxi_space.shape == (5, 5, 5, 4)
    np.testing.assert_array_equal(taxi_space.radix, [100, 20, 4, 1])
    for row, col, p, d in itertools.product(range(5), range(5), range(5), range(4)):
        s = taxi_space.state(((row * 5 + col) * 5 + p) * 4 + d)
        assert (s.row, s.col) == (row, col)
        assert s.passenger == ["R", "G", "Y", "B", "taxi"][p] and s.destination == "RGYB"[d]


def test_last_variable_fastest_and_iteration_order():
    sp_ = FactoredSpace([("a", 2), ("b", ["x", "y", "z"])])
    assert [tuple(s) for s in sp_] == [(0, "x"), (0, "y"), (0, "z"), (1, "x"), (1, "y"), (1, "z")]
    assert [sp_.index(s) for s in sp_.states()] == list(range(6))
    assert sp_.index((1, "y")) == 4 and sp_.index([1, "y"]) == 4


def test_docstring_example(taxi_space):
    s = taxi_space.state(17)
    assert (s.row, s.col, s.passenger, s.destination) == (0, 0, "taxi", "G")
    assert taxi_space.index(s) == 17 and s.index == 17


# ---- vectorized encode / decode -------------------------------------------------------------
@st.composite
def spaces_and_indices(draw):
    sizes = draw(st.lists(st.integers(1, 7), min_size=1, max_size=5))
    sp_ = FactoredSpace([(f"v{i}", n) for i, n in enumerate(sizes)])
    idx = draw(st.lists(st.integers(0, sp_.size - 1), min_size=0, max_size=30))
    return sp_, np.array(idx, dtype=np.int64)


@settings(max_examples=60, deadline=None)
@given(spaces_and_indices())
def test_encode_decode_round_trip(case):
    sp_, idx = case
    codes = sp_.decode(idx)
    assert codes.shape == (idx.size, len(sp_.shape))
    np.testing.assert_array_equal(sp_.encode(codes), idx)
    for i, c in zip(idx.tolist(), codes.tolist(), strict=True):
        # scalar paths agree with the vectorized ones
        assert list(sp_.codes(sp_.state(i))) == c
        assert sp_.index(sp_.state(i)) == i
        # mixed radix by hand
        v = 0
        for code, n in zip(c, sp_.shape, strict=True):
            v = v * n + code
        assert v == i


def test_decode_all_and_columns(taxi_space):
    codes = taxi_space.decode()
    assert codes.shape == (500, 4)
    np.testing.assert_array_equal(taxi_space.encode(codes), np.arange(500))
    cols = taxi_space.columns(np.array([17, 499]))
    assert cols["passenger"].tolist() == [4, 4] and cols["destination"].tolist() == [1, 3]
    assert taxi_space.encode(np.array([0, 0, 4, 1])) == 17  # a single state


# ---- State -------------------------------------------------------------------------------------
def test_state_access_hash_equality(taxi_space):
    s = taxi_space.make(2, 3, "taxi", "R")
    assert s == taxi_space.make(row=2, col=3, passenger="taxi", destination="R")
    assert s[2] == "taxi" and len(s) == 4 and list(s) == [2, 3, "taxi", "R"]
    assert s.as_dict() == {"row": 2, "col": 3, "passenger": "taxi", "destination": "R"}
    assert {s: 1}[taxi_space.state(taxi_space.index(s))] == 1
    assert s.space is taxi_space
    assert s.replace(row=0) == taxi_space.make(0, 3, "taxi", "R")
    assert repr(s) == "State(row=2, col=3, passenger='taxi', destination='R')"
    with pytest.raises(AttributeError, match="immutable"):
        s.row = 1
    with pytest.raises(AttributeError, match=r"state has no variable 'speed'; variables: row, col"):
        _ = s.speed
    other = FactoredSpace([("row", 5), ("col", 5), ("passenger", 5), ("destination", 4)])
    assert s != other.make(2, 3, 4, 0)


def test_state_and_space_pickle_and_copy(taxi_space):
    s = taxi_space.make(1, 4, "G", "B")
    for clone in (pickle.loads(pickle.dumps(s)), copy.deepcopy(s), copy.copy(s)):
        assert clone == s and hash(clone) == hash(s) and clone.passenger == "G"
    sp2 = pickle.loads(pickle.dumps(taxi_space))
    assert sp2 == taxi_space and hash(sp2) == hash(taxi_space)
    assert sp2.index((1, 4, "G", "B")) == taxi_space.index(s)
    np.testing.assert_array_equal(sp2.radix, taxi_space.radix)
    v = pickle.loads(pickle.dumps(Variable("p", ["a", "b"])))
    assert v.code("b") == 1 and v == Variable("p", ["a", "b"])


def test_spec_round_trip(taxi_space):
    assert FactoredSpace(taxi_space.to_spec()) == taxi_space
    assert repr(Variable("row", 5)) == "Variable('row', 5)"
    assert repr(Variable("p", ["a"])) == "Variable('p', ['a'])"


# ---- errors ----------------------------------------------------------------------------------------
def test_unknown_value_messages(taxi_space):
    with pytest.raises(
        SpaceError, match=r"variable 'passenger': unknown value 'X'; known: 'R', 'G', 'Y', 'B', 'taxi'"
    ):
        taxi_space.index((0, 0, "X", "R"))
    with pytest.raises(SpaceError, match=r"variable 'row': unknown value 5; known: 0, 1, 2, 3, 4"):
        taxi_space.make(5, 0, "R", "G")
    big = Variable("n", 20)
    with pytest.raises(SpaceError, match=r"known: 0, 1, 2, 3, 4, 5, 6, 7, \.\.\."):
        big.code(99)
    with pytest.raises(SpaceError, match="unknown value True"):
        big.code(True)  # a bool is not an integer value
    assert Variable("flag", [False, True]).code(True) == 1
    assert big.code(np.int64(3)) == 3
    with pytest.raises(SpaceError, match=r"unknown value \[1\]"):
        big.code([1])  # unhashable


def test_index_out_of_range_messages(taxi_space):
    with pytest.raises(SpaceError, match=r"state index 500 out of range \[0, 500\)"):
        taxi_space.state(500)
    with pytest.raises(SpaceError, match=r"state index -1 out of range"):
        taxi_space.state(-1)
    with pytest.raises(ModelTypeError, match="state index must be an integer; got float"):
        taxi_space.state(1.0)
    with pytest.raises(ModelTypeError, match="got bool"):
        taxi_space.state(True)
    with pytest.raises(SpaceError, match=r"state index 600 out of range \[0, 500\)"):
        taxi_space.decode(np.array([3, 600]))
    with pytest.raises(ModelTypeError, match="decode expects integer indices; got dtype float64"):
        taxi_space.decode(np.array([1.0]))
    with pytest.raises(SpaceError, match=r"code 5 out of range \[0, 5\) for variable 'col' \(row 1\)"):
        taxi_space.encode(np.array([[0, 0, 0, 0], [0, 5, 0, 0]]))
    with pytest.raises(SpaceError, match=r"code -1 out of range \[0, 4\) for variable 'destination'"):
        taxi_space.encode(np.array([0, 0, 0, -1]))
    with pytest.raises(SpaceError, match=r"encode expects codes of shape \(n, 4\); got \(2, 3\)"):
        taxi_space.encode(np.zeros((2, 3), dtype=int))
    with pytest.raises(ModelTypeError, match="encode expects integer codes"):
        taxi_space.encode(np.zeros((2, 4)))


def test_construction_errors(taxi_space):
    with pytest.raises(SpaceError, match="duplicate variable names: a"):
        FactoredSpace([("a", 2), ("a", 3)])
    with pytest.raises(SpaceError, match="at least one variable"):
        FactoredSpace([])
    with pytest.raises(SpaceError, match=r"variable name must be a Python identifier; got '1x'"):
        FactoredSpace([("1x", 2)])
    with pytest.raises(SpaceError, match=r"variable 'a': size must be >= 1; got 0"):
        FactoredSpace([("a", 0)])
    with pytest.raises(SpaceError, match=r"variable 'a': empty domain"):
        FactoredSpace([("a", [])])
    with pytest.raises(SpaceError, match=r"variable 'a': duplicate value 'x'"):
        FactoredSpace([("a", ["x", "x"])])
    with pytest.raises(ModelTypeError, match=r"variable 'a': value \[1\] is not hashable"):
        FactoredSpace([("a", [[1]])])
    with pytest.raises(ModelTypeError, match="domain must be a size"):
        FactoredSpace([("a", "abc")])
    with pytest.raises(ModelTypeError, match=r"each variable must be a \(name, domain\) pair"):
        FactoredSpace([("a", 2, 3)])
    with pytest.raises(ModelTypeError, match="variables must be a sequence"):
        FactoredSpace("ab")
    with pytest.raises(SpaceError, match=r"has 4 values \(row, col, passenger, destination\); got 3"):
        taxi_space.index((0, 0, "R"))
    with pytest.raises(ModelTypeError, match="expected a State or a tuple of values; got int"):
        taxi_space.codes(3)
    with pytest.raises(SpaceError, match="belongs to another space"):
        taxi_space.codes(FactoredSpace([("x", 4)]).state(0))
    with pytest.raises(SpaceError, match="unknown variable 'x'"):
        taxi_space.variable("x")
    with pytest.raises(SpaceError, match=r"unknown variable\(s\) z"):
        taxi_space.make(row=0, col=0, passenger="R", destination="G", z=1)
    with pytest.raises(SpaceError, match=r"missing value\(s\) for destination"):
        taxi_space.make(row=0, col=0, passenger="R")
    with pytest.raises(ModelTypeError, match="either positionally or by name"):
        taxi_space.make(0, col=0)
    with pytest.raises(SpaceError, match="unknown variable 'speed'"):
        taxi_space.state(0).replace(speed=1)
    with pytest.raises(SpaceError, match="unknown value 9"):
        taxi_space.state(0).replace(row=9)
    assert taxi_space.position("passenger") == 2 and taxi_space.code("destination", "B") == 3
    assert isinstance(taxi_space.state(0), State)
