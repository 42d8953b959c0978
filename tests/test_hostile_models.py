"""Hostile models: bad indices, in-place edits, overflow, floats as indices, corrupt files.

Each case must end in one of hmdp's own errors (or its overflow warning), never in a crash,
a silent truncation or a converged=True over inf.
"""

from __future__ import annotations

import io
import pickle
import warnings
import zipfile

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmdp import SMDP, ConvergenceError, FactoredSpace, ModelError, ModelTypeError, TabularMDP
from hmdp._errors import ConvergenceWarning, FileFormatError, ValueOverflowWarning
from hmdp.solvers import policy_evaluation, policy_iteration, soft_value_iteration, value_iteration

FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def ring(S: int = 4, A: int = 2, gamma: float = 0.9, reward: float = 1.0) -> TabularMDP:
    """A deterministic ring: action a moves a + 1 states ahead."""
    P = np.zeros((A, S, S))
    for a in range(A):
        P[a, np.arange(S), (np.arange(S) + a + 1) % S] = 1.0
    return TabularMDP.from_arrays(P, np.full(S, reward), gamma)


def stacked_csr(S: int, A: int) -> sp.csr_matrix:
    """A valid (S*A, S) transition matrix in CSR, one entry per row."""
    rows = np.arange(S * A)
    return sp.csr_matrix((np.ones(S * A), ((rows // A + rows % A + 1) % S, rows)), shape=(S, S * A)).T.tocsr()


# ---- out-of-range and inconsistent indices -----------------------------------------------------
bad_index = st.one_of(st.integers(-(2**31), -1), st.integers(0, 2**31 - 1))


@FAST
@given(S=st.integers(1, 6), A=st.integers(1, 3), bad=bad_index, where=st.integers(0, 100))
def test_out_of_range_column_is_refused_everywhere(S, A, bad, where):
    if 0 <= bad < S:
        bad += S  # make it out of range
    T = stacked_csr(S, A)
    k = where % T.nnz
    T.indices[k] = bad  # scipy does not check this; toarray() or T @ x would read out of bounds
    R = np.zeros((S, A))
    with pytest.raises(
        ModelError, match=rf"transitions: row \d+ has column index {bad}, out of range \[0, {S}\)"
    ):
        TabularMDP(T, R, 0.9)
    # the same matrix per action, and as CSC / COO with a bad coordinate
    per_action = [sp.csr_matrix((S, S)) for _ in range(A)]
    per_action[0] = sp.csr_matrix((np.ones(S), np.full(S, bad % (2**31)), np.arange(S + 1)), shape=(S, S))
    if not 0 <= bad % (2**31) < S:
        with pytest.raises(ModelError, match=r"P\[0\]: row \d+ has column index"):
            TabularMDP.from_arrays(per_action, np.zeros(S), 0.9)
    csc = sp.csc_matrix(stacked_csr(S, A))
    csc.indices[k] = bad if not 0 <= bad < S * A else bad + S * A  # CSC indices are rows
    with pytest.raises(ModelError, match=rf"out of range \[0, {S * A}\)"):
        TabularMDP(csc, R, 0.9)
    coo = stacked_csr(S, A).tocoo()
    coo.col[k] = bad
    with pytest.raises(ModelError, match=rf"entry {k} has column index {bad}, out of range"):
        TabularMDP(coo, R, 0.9)


@FAST
@given(S=st.integers(1, 6), bad=bad_index)
def test_smdp_out_of_range_successor_is_refused_at_construction(S, bad):
    if 0 <= bad < S:
        bad += S
    m = ring(S, 1).to_smdp()
    idx = m.indices.astype(np.int64)
    idx[0] = bad
    with pytest.raises(ModelError, match=rf"state 0, action 0: weight .* to successor {bad}"):
        SMDP(m.indptr, idx, m.weights, m.rewards, m.terminal, m.terminal_values, m.available)


@pytest.mark.parametrize(
    ("indptr", "match"),
    [
        (np.array([0, 2, 1, 3, 4]), "never decrease"),
        (np.array([0, 1, 2, 3, 9]), r"indptr\[-1\] = 9"),
        (np.array([1, 1, 2, 3, 4]), r"indptr\[0\] = 1"),
        (np.array([0, 1, 2, 4]), "n_rows \\+ 1 = 5 entries"),
    ],
)
def test_bad_row_pointers_are_refused(indptr, match):
    T = stacked_csr(2, 2)
    bad = sp.csr_matrix((2 * 2, 2))
    bad.data, bad.indices, bad.indptr = T.data, T.indices, indptr  # as a file or a careless caller might
    with pytest.raises(ModelError, match=match):
        TabularMDP(bad, np.zeros((2, 2)), 0.9)


def test_negative_and_nan_probabilities_are_refused():
    T = stacked_csr(3, 1)
    T.data[1] = np.nan
    with pytest.raises(ModelError, match=r"state 1, action 'a0': transition probability to state \d is nan"):
        TabularMDP(T, np.zeros((3, 1)), 0.9)
    T = stacked_csr(3, 1)
    T.data[2] = -1.0
    with pytest.raises(ModelError, match=r"is -1\.0"):
        TabularMDP(T, np.zeros((3, 1)), 0.9)


# ---- in-place edits ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "edit",
    [
        lambda m: m.rewards.__setitem__((0, 0), 5.0),
        lambda m: m.terminal.__setitem__(1, True),
        lambda m: m.initial.__setitem__(0, 1.0),
        lambda m: m.available.__setitem__((0, 0), False),
        lambda m: m.transitions.data.__setitem__(0, 0.5),
        lambda m: m.transitions.indices.__setitem__(0, 99),
        lambda m: m.transitions.indptr.__setitem__(1, 0),
        lambda m: m.successors(0, 0)[0].__setitem__(0, 99),
        lambda m: m.to_smdp().weights.__setitem__(0, 2.0),
        lambda m: m.to_smdp().terminal.__setitem__(0, True),
        lambda m: m.to_smdp().rewards.__setitem__((0, 0), 1e9),
        lambda m: m.to_smdp().indices.__setitem__(0, -5),
    ],
)
def test_in_place_edits_are_refused_and_solves_unchanged(edit):
    m = ring(4, 2)
    before = value_iteration(m).values.copy()
    with pytest.raises(ValueError, match="read-only"):
        edit(m)
    after = value_iteration(m)
    assert after.converged
    np.testing.assert_array_equal(after.values, before)


def test_attributes_cannot_be_reassigned():
    m = ring()
    for name, value in [("gamma", 0.5), ("terminal", np.ones(4, bool)), ("rewards", np.zeros((4, 2)))]:
        with pytest.raises(AttributeError, match=rf"immutable: cannot set '{name}'; use mdp.replace"):
            setattr(m, name, value)
    with pytest.raises(AttributeError):
        m.to_smdp().weights = np.zeros(4)  # frozen dataclass


def test_terminal_edit_after_solve_cannot_give_silent_inf():
    """The reproduced bug: m.terminal[1] = False after a solve gave -inf with converged=True."""
    P = np.zeros((1, 3, 3))
    P[0, 0, 1] = P[0, 2, 2] = 1.0
    m = TabularMDP.from_arrays(P, np.array([1.0, 0.0, 0.0]), 0.9, terminal=np.array([False, True, False]))
    value_iteration(m)
    with pytest.raises(ValueError, match="read-only"):
        m.terminal[1] = False
    sol = value_iteration(m)
    assert sol.converged and np.isfinite(sol.values).all()
    # the supported way is validated: state 1 has no transitions of its own to fall back on
    with pytest.raises(ModelError, match=r"state 1, action 'a0': transition probabilities sum to 0"):
        m.replace(terminal=np.array([False, False, False]))
    changed = m.replace(terminal=np.array([False, True, True]))
    assert changed.terminal[2] and not m.terminal[2]


def test_callers_arrays_stay_theirs():
    P = np.zeros((1, 2, 2))
    P[0, :, 1] = 1.0
    R = np.zeros(2)
    term = np.array([False, True])
    m = TabularMDP.from_arrays(P, R, 0.9, terminal=term)
    R[0] = 100.0  # the caller's arrays stay writable and no longer reach the model
    term[1] = False
    P[0, 0, 0] = 7.0
    assert m.rewards[0, 0] == 0.0 and m.terminal[1] and m.transitions.toarray()[0, 0] == 0.0
    assert R.flags.writeable and term.flags.writeable


def test_copy_replace_and_pickle_keep_models_immutable():
    m = ring()
    c = m.copy()
    assert c is not m and not np.shares_memory(c.rewards, m.rewards)
    r = m.replace(rewards=np.arange(4.0))
    np.testing.assert_array_equal(r.rewards[:, 1], np.arange(4.0))
    assert (m.rewards == 1.0).all()
    with pytest.raises(ModelError, match="reward is nan"):
        m.replace(rewards=np.array([0.0, np.nan, 0.0, 0.0]))
    for model in (pickle.loads(pickle.dumps(m)), pickle.loads(pickle.dumps(m.to_smdp()))):
        with pytest.raises(ValueError, match="read-only"):
            model.rewards[0, 0] = 3.0
    s = m.to_smdp().replace(rewards=np.zeros((4, 2)))
    assert (s.rewards == 0).all() and (m.to_smdp().rewards == 1.0).all()
    assert np.shares_memory(s.indices, m.to_smdp().indices)  # unchanged fields are shared, read-only


# ---- overflow ----------------------------------------------------------------------------------
@FAST
@given(scale=st.floats(1e306, 1.7e308), gamma=st.floats(0.5, 0.999))
def test_overflow_is_reported_never_converged(scale, gamma):
    if scale / (1.0 - gamma) < 1.8e308:
        scale = 1.7e308  # make sure it overflows: scale / (1 - gamma) > float max
    m = ring(3, 2, gamma=gamma, reward=scale)
    for solve in (
        lambda: value_iteration(m),
        lambda: value_iteration(m, method="gauss-seidel"),
        lambda: policy_iteration(m, evaluation="modified"),
        lambda: soft_value_iteration(m),
    ):
        with pytest.warns(ValueOverflowWarning, match="values overflowed float64"):
            res = solve()
        assert not res.converged and res.error_bound == np.inf
    with pytest.warns(ValueOverflowWarning, match="overflowed"):
        v = policy_evaluation(m, np.zeros(3, dtype=np.int64))
    assert not np.isfinite(v).all()
    with pytest.raises(ConvergenceError, match="values overflowed"):
        value_iteration(m, strict=True)


def test_no_overflow_no_warning():
    m = ring(3, 2, gamma=0.9, reward=1e300)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = value_iteration(m, tol=1e290)  # values of 1e301: float64 resolves them to about 1e286
        assert res.converged and res.error_bound <= 1e290
    # an absolute tol of 1e-8 on such values is below float64's rounding: said, not claimed met
    with pytest.warns(ConvergenceWarning, match="below what float64 can guarantee"):
        res = value_iteration(m)
    assert not res.converged and 1e-8 < res.error_bound < 1e290 and np.isfinite(res.values).all()


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_rewards_are_refused_at_construction(bad):
    R = np.zeros((3, 2))
    R[1, 1] = bad
    P = np.broadcast_to(np.eye(3), (2, 3, 3))
    with pytest.raises(ModelError, match=rf"state 1, action 'a1': reward is {bad!r}"):
        TabularMDP.from_arrays(P, R, 0.9)
    # where a pair is unavailable its reward means nothing, so any value is accepted there (stored 0)
    avail = np.ones((3, 2), dtype=bool)
    avail[1, 1] = False
    m = TabularMDP.from_arrays(P, R, 0.9, available=avail)
    assert m.rewards[1, 1] == 0.0


# ---- floats and bools as indices -------------------------------------------------------------
SPACE3 = FactoredSpace([("x", 3)])


def table(**changes):
    """A valid three-state table (one action), with some columns replaced."""
    args = dict(
        state=np.array([0, 1, 2]),
        action=np.array([0, 0, 0]),
        next_state=np.array([1, 2, 0]),
        probability=np.ones(3),
        reward=np.ones(3),
        gamma=0.9,
    )
    args.update(changes)
    return TabularMDP.from_table(SPACE3, ["go"], **args)


@FAST
@given(name=st.sampled_from(["state", "action", "next_state"]), frac=st.floats(0.01, 0.99))
def test_from_table_refuses_fractional_indices(name, frac):
    good = {"state": [0, 1, 2], "action": [0, 0, 0], "next_state": [1, 2, 0]}[name]
    bad = np.array(good, dtype=float)
    bad[1] += frac
    with pytest.raises(ModelTypeError, match=rf"from_table: {name} must hold integer indices; entry 1 is"):
        table(**{name: bad})


def test_from_table_whole_floats_equal_ints_and_bools_are_refused():
    a = table()
    b = table(state=np.array([0.0, 1.0, 2.0]), next_state=np.array([1.0, 2.0, 0.0]))
    assert (a.transitions != b.transitions).nnz == 0
    with pytest.raises(ModelTypeError, match="from_table: action must hold integer indices; got booleans"):
        table(action=np.array([False, False, False]))
    with pytest.raises(ModelTypeError, match="from_table: state must hold integer indices; entry 0 is nan"):
        table(state=np.array([np.nan, 1.0, 2.0]))


def test_smdp_refuses_float_indices_and_masks():
    m = ring(3, 1).to_smdp()
    with pytest.raises(ModelTypeError, match="SMDP indices must hold integers; got dtype float64"):
        SMDP(m.indptr, m.indices + 0.5, m.weights, m.rewards, m.terminal, m.terminal_values, m.available)
    with pytest.raises(ModelTypeError, match="SMDP indptr must hold integers"):
        SMDP(
            m.indptr.astype(float),
            m.indices,
            m.weights,
            m.rewards,
            m.terminal,
            m.terminal_values,
            m.available,
        )
    with pytest.raises(ModelTypeError, match="SMDP terminal must be a boolean mask"):
        SMDP(m.indptr, m.indices, m.weights, m.rewards, np.full(3, 0.5), m.terminal_values, m.available)


# ---- corrupt, truncated and oversized files ----------------------------------------------------
@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("hostile") / "ring.npz"
    ring(5, 2).save(path)
    return path, path.read_bytes()


def members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {n: z.read(n) for n in z.namelist()}


def write_zip(path, parts: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for n, b in parts.items():
            z.writestr(n, b)


@FAST
@given(cut=st.floats(0.0, 0.999))
def test_truncated_files_raise_file_format_error(saved, tmp_path_factory, cut):
    _, data = saved
    bad = tmp_path_factory.mktemp("cut") / "cut.npz"
    bad.write_bytes(data[: int(cut * len(data))])
    with pytest.raises(FileFormatError, match=r"cut\.npz"):
        TabularMDP.load(bad)


@FAST
@given(junk=st.binary(min_size=0, max_size=300))
def test_garbage_files_raise_file_format_error(tmp_path_factory, junk):
    bad = tmp_path_factory.mktemp("junk") / "junk.npz"
    bad.write_bytes(junk)
    with pytest.raises(FileFormatError, match=r"junk\.npz"):
        TabularMDP.load(bad)


@FAST
@given(pos=st.integers(0, 10**6), byte=st.integers(0, 255))
def test_flipped_bytes_never_crash(saved, tmp_path_factory, pos, byte):
    _, data = saved
    raw = bytearray(data)
    raw[pos % len(raw)] = byte
    bad = tmp_path_factory.mktemp("flip") / "flip.npz"
    bad.write_bytes(bytes(raw))
    try:
        m = TabularMDP.load(bad)
    except FileFormatError as exc:
        assert "flip.npz" in str(exc)
    else:
        assert value_iteration(m).converged  # a flip that leaves a valid model (e.g. in padding)


def npy_header(shape, descr="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_oversized_member_is_refused_before_allocating(saved, tmp_path):
    _, data = saved
    parts = members(data)
    parts["data.npy"] = npy_header((10**11,)) + b"\0" * 64  # claims 745 GiB
    bad = tmp_path / "huge.npz"
    write_zip(bad, parts)
    with pytest.raises(FileFormatError, match=r"huge\.npz.*array 'data' claims shape \(100000000000,\)"):
        TabularMDP.load(bad)


def test_missing_member_bad_header_and_wrong_kinds(saved, tmp_path):
    _, data = saved
    parts = members(data)
    for name, change, match in [
        ("nodata", {"data.npy": None}, "it has no array 'data'"),
        ("badjson", {"header.npy": None, "header": None}, "it has no array 'header'"),
        (
            "objdtype",
            {"rewards.npy": npy_header((5, 2), "|O") + b"\0" * 80},
            "array 'rewards' has dtype object",
        ),
        ("wrongdim", {"rewards.npy": npy_header((10,)) + b"\0" * 80}, "expected 2 dimensions"),
        (
            "badidx",
            {"indices.npy": npy_header((10,), "<i4") + np.full(10, 77, "<i4").tobytes()},
            "out of range",
        ),
    ]:
        p = dict(parts)
        for k, v in change.items():
            if v is None:
                p.pop(k, None)
            else:
                p[k] = v
        bad = tmp_path / f"{name}.npz"
        write_zip(bad, p)
        with pytest.raises(FileFormatError, match=rf"{name}\.npz.*{match}"):
            TabularMDP.load(bad)
    buf = io.BytesIO()
    np.save(buf, np.array("{not json"))
    p = dict(parts, **{"header.npy": buf.getvalue()})
    write_zip(tmp_path / "json.npz", p)
    with pytest.raises(FileFormatError, match=r"json\.npz.: its header is not valid JSON"):
        TabularMDP.load(tmp_path / "json.npz")


def test_policy_and_solution_loaders_raise_file_format_error(saved, tmp_path):
    from hmdp.io import load_policy, load_solution

    path, data = saved
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really a zip")
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    for loader in (lambda p: load_policy(p, None), load_solution):
        for name in ("junk", "cut"):
            with pytest.raises(FileFormatError, match=rf"{name}\.npz"):
                loader(tmp_path / f"{name}.npz")
        with pytest.raises(FileFormatError, match=r"is not an hmdp\.Hierarchical"):
            loader(path)  # a model file, not a policy or solution


def test_unchecked_internal_models_are_validated_on_first_solve():
    # the hierarchy wraps its own kernels' arrays unchecked; a flat solver checks them before any kernel
    m = ring(3, 1).to_smdp()
    idx = m.indices.copy()
    idx[1] = 40
    raw = SMDP._wrap_unchecked(
        indptr=m.indptr.copy(),
        indices=idx,
        weights=m.weights.copy(),
        rewards=m.rewards.copy(),
        terminal=m.terminal.copy(),
        terminal_values=m.terminal_values.copy(),
        available=m.available.copy(),
    )
    with pytest.raises(ModelError, match=r"state 1, action 0: weight .* to successor 40"):
        value_iteration(raw)
    with pytest.raises(ValueError, match="read-only"):
        raw.indices[1] = 0
