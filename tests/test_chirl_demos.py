"""Demonstrations: splitting by context, macro pairs from call stacks, statistics, npz, every error."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

from chirl import CHIRLError, DemonstrationError, Demonstrations, LeafProblem, Segment
from chirl._demos import ImitationTrajectory
from hmdp import SMDP
from tests._chirl_helpers import taxi_hierarchy

G = 0.9


def leaf_problems(h):
    # Nav(R) leaf: 6 cells, target 3 terminal; actions north (s -> s+1) and south (s -> s-1)
    S, A = 6, 2
    W = np.zeros((S * A, S))
    for s in range(S):
        W[s * A + 0, min(s + 1, S - 1)] = G
        W[s * A + 1, max(s - 1, 0)] = G
    term = np.zeros(S, dtype=bool)
    term[3] = True
    avail = np.ones((S, A), dtype=bool)
    avail[0, 1] = False  # no south from cell 0
    nav = SMDP.from_arrays(sp.csr_matrix(W), np.zeros((S, A)), terminal=term, available=avail)
    nav_map = np.array([0, 1, 2, 3, 4, 5, -1])  # flat 6 (passenger in taxi) is off Nav
    # Get leaf: abstract 0 (far), 1 (at the passenger), 2 (passenger in taxi, terminal); pickup, Nav(R)
    Wg = np.zeros((3 * 2, 3))
    Wg[0 * 2 + 0, 0] = G  # pickup far away: stays
    Wg[0 * 2 + 1, 1] = 0.7  # Nav(R): exit kernel E[g^N] onto the passenger's cell
    Wg[1 * 2 + 0, 2] = G
    Wg[1 * 2 + 1, 1] = G
    get = SMDP.from_arrays(sp.csr_matrix(Wg), np.zeros((3, 2)), terminal=np.array([False, False, True]))
    get_map = np.array([0, 0, 0, 1, 1, 1, 2])
    feats = np.eye(6)
    return [
        LeafProblem(
            h.context("Get/Nav(R)"), nav, feats, ("north", "south"), state_map=nav_map, subtask="Nav(R)"
        ),
        LeafProblem(h.context("Get"), get, np.eye(3), ("pickup", "Nav(R)"), state_map=get_map, subtask="Get"),
    ]


# Nav(R) walks north 0 -> 1 -> 2 -> 3 (its terminal target) and returns; Get, at the passenger
# (flat 3, abstract 1), picks up: flat 6 (abstract 2, passenger in taxi). Every step has W > 0.
STACK_TRAJ = (
    [0, 1, 2, 3, 6],
    ["north", "north", "north", "pickup"],
    [("Root", "Get", "Nav(R)")] * 3 + [("Root", "Get")],
)


def test_from_stacks_builds_macro_pairs():
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    d = Demonstrations.from_stacks(h, [STACK_TRAJ], probs)
    assert len(d) == 2 and d.n_trajectories == 1
    get, nav = d.segments  # outer frame first
    assert get.context.label == "Get"
    np.testing.assert_array_equal(
        get.states, [0, 1, 2]
    )  # called at flat 0, Nav(R) returned at 3 (step 3), pickup -> 6
    np.testing.assert_array_equal(get.actions, [1, 0])  # Nav(R), pickup
    np.testing.assert_array_equal(get.steps, [0, 3, 4])
    assert nav.context.label == "Get/Nav(R)"
    np.testing.assert_array_equal(nav.states, [0, 1, 2, 3])
    np.testing.assert_array_equal(nav.actions, [0, 0, 0])
    np.testing.assert_array_equal(nav.steps, [0, 1, 2, 3])
    # statistics on the leaf: mu_D counts pairs, nu_D subtracts the model's weights W(s_t, a_t, .)
    st = d.statistics(probs[1])
    np.testing.assert_array_equal(st.mu, [1, 1, 0])
    np.testing.assert_allclose(st.nu, [1 - 0.0, 1 - 0.7, -G])
    np.testing.assert_array_equal(st.counts, [[0, 1], [1, 0], [0, 0]])
    # Nav(R): one pair at each of 0, 1, 2 (north), each sending G onto the next cell; 3 only entered
    st = d.statistics(probs[0])
    np.testing.assert_array_equal(st.mu, [1, 1, 1, 0, 0, 0])
    np.testing.assert_allclose(st.nu, [1, 1 - G, 1 - G, -G, 0, 0])


def test_from_episodes_uses_states_actions_stacks():
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    states, actions, stacks = STACK_TRAJ
    ep = SimpleNamespace(states=states, actions=actions, stacks=stacks)
    a = Demonstrations.from_episodes(h, [ep], probs)
    b = Demonstrations.from_stacks(h, [STACK_TRAJ], probs)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.actions, y.actions)


def test_from_arrays_splits_where_the_label_changes():
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    d = Demonstrations.from_arrays(
        h,
        [
            (
                [0, 1, 2, 5, 4],
                ["north", "north", "Nav(R)", "south"],
                ["Get/Nav(R)", "Get/Nav(R)", "Get", "Get/Nav(R)"],
            )
        ],
        probs,
    )
    labels = [s.context.label for s in d]
    assert labels == ["Get/Nav(R)", "Get", "Get/Nav(R)"]
    np.testing.assert_array_equal(d.segments[0].states, [0, 1, 2])
    np.testing.assert_array_equal(d.segments[1].states, [0, 1])  # flat 2 -> abstract 0, flat 5 -> 1
    np.testing.assert_array_equal(d.segments[2].states, [5, 4])
    assert d.n_pairs() == 4 and d.n_pairs("Get") == 1
    assert [c.label for c in d.contexts] == ["Get", "Get/Nav(R)"]


def test_save_load_round_trip(tmp_path):
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    d = Demonstrations.from_stacks(h, [STACK_TRAJ, STACK_TRAJ], probs)
    f = tmp_path / "demos.npz"
    d.save(f)
    e = Demonstrations.load(f)
    assert e.hierarchy == h and e.n_trajectories == 2 and len(e) == len(d)
    for x, y in zip(d, e, strict=True):
        assert x.context == y.context and x.trajectory == y.trajectory
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.steps, y.steps)
    for p in probs:
        np.testing.assert_array_equal(d.statistics(p).nu, e.statistics(p).nu)
    sub = d.subset([1])
    assert sub.n_trajectories == 1 and {s.trajectory for s in sub} == {0}
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    with pytest.raises(DemonstrationError, match="not a chirl demonstrations file"):
        Demonstrations.load(tmp_path / "other.npz")


def stack_error(traj):
    h = taxi_hierarchy()
    Demonstrations.from_stacks(h, [STACK_TRAJ, traj], leaf_problems(h))


def arrays_error(traj):
    h = taxi_hierarchy()
    Demonstrations.from_arrays(h, [traj], leaf_problems(h))


@pytest.mark.parametrize(
    ("build", "traj", "match"),
    [
        (
            arrays_error,
            ([0, 1, 2], ["north", "north"], ["Get/Nav(R)", "Get/Nav(Q)"]),
            r"trajectory 0, step 1: bad context label 'Get/Nav\(Q\)'",
        ),
        (
            arrays_error,
            ([0, 1, 2], ["north", "north"], ["Get/Nav(R)", "Put"]),
            r"trajectory 0, step 1: no leaf problem for context 'Put'",
        ),
        (
            arrays_error,
            ([5, 6], ["north"], ["Get/Nav(R)"]),
            r"trajectory 0, step 1: state 6 is outside the leaf MDP of context 'Get/Nav\(R\)' "
            r"\(subtask Nav\(R\)\)",
        ),
        (
            arrays_error,
            ([0, 99], ["north"], ["Get/Nav(R)"]),
            r"trajectory 0, step 1: state 99 out of range \[0, 7\)",
        ),
        (
            arrays_error,
            ([2, 3, 4], ["north", "north"], ["Get/Nav(R)", "Get/Nav(R)"]),
            r"trajectory 0, step 1: leaf state 3 is terminal in the leaf MDP of context 'Get/Nav\(R\)'",
        ),
        (
            arrays_error,
            ([0, 1], ["fly"], ["Get/Nav(R)"]),
            r"trajectory 0, step 0: action 'fly' is not an action of the leaf MDP .*actions: north, south",
        ),
        (
            arrays_error,
            ([0, 0], ["south"], ["Get/Nav(R)"]),
            r"trajectory 0, step 0: action 'south' is not available at leaf state 0",
        ),
        (arrays_error, ([0], [], []), r"trajectory 0, step 0: empty trajectory"),
        (arrays_error, ([0, 1, 2], ["north"], ["Get/Nav(R)"]), r"trajectory 0: 3 states for 1 actions"),
        (arrays_error, ([0, 1], ["north"], ["Get/Nav(R)", "Get"]), r"trajectory 0: 2 labels for 1 actions"),
        (
            arrays_error,
            ([0.5, 1], ["north"], ["Get/Nav(R)"]),
            r"trajectory 0, step 0: a state must be an int",
        ),
        (
            stack_error,
            ([0, 1], ["north"], [("Root", "Nav(R)")]),
            r"trajectory 1, step 0: call stack Root/Nav\(R\) is not a context",
        ),
        (stack_error, ([0, 1], ["north"], [()]), r"trajectory 1, step 0: empty call stack"),
        (
            stack_error,
            ([3, 6], ["north"], [("Root", "Get", "Nav(R)")]),
            r"trajectory 1, step 1: state 6 is outside the leaf MDP of context 'Get/Nav\(R\)'",
        ),
    ],
)
def test_every_demonstration_error(build, traj, match):
    with pytest.raises(DemonstrationError, match=match):
        build(traj)


def test_segment_level_errors():
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    with pytest.raises(DemonstrationError, match=r"trajectory 0, step 0: empty segment of context 'Get'"):
        Demonstrations.from_segments(h, [("Get", [0], [])], problems=probs)
    with pytest.raises(DemonstrationError, match=r"trajectory 3, step 4: empty segment"):
        Demonstrations(h, [Segment(h.context("Get"), np.array([0]), np.zeros(0, np.int64), 3, np.array([4]))])
    with pytest.raises(DemonstrationError, match=r"trajectory 0: expected \(label, states, actions\)"):
        Demonstrations.from_segments(h, [("Get", [0, 1])])
    d = Demonstrations.from_segments(h, [("Get", [0, 1], [5])])  # leaf indices, unchecked without problems
    with pytest.raises(
        DemonstrationError, match=r"trajectory 0, step 0: leaf action 5 out of range \[0, 2\)"
    ):
        d.statistics(probs[1])
    d = Demonstrations.from_segments(h, [("Get", [0, 7], [0])])
    with pytest.raises(
        DemonstrationError, match=r"trajectory 0, step 1: leaf state 7 is outside the leaf MDP"
    ):
        d.validate(probs)
    with pytest.raises(DemonstrationError, match="bad context label"):
        Demonstrations.from_segments(h, [("Taxi", [0, 1], [0])])
    assert issubclass(DemonstrationError, ValueError)


def test_construction_refuses_a_step_the_dynamics_cannot_make():
    h = taxi_hierarchy()
    probs = leaf_problems(h)
    # north moves one cell (s -> s+1): from leaf 1 it reaches leaf 2 only, never 3
    jump = ([0, 1, 3, 6], ["north", "north", "pickup"], [("Root", "Get", "Nav(R)")] * 2 + [("Root", "Get")])
    nav_msg = (
        r"trajectory 1, step 1: action 'north' at leaf state 1 cannot lead to leaf state 3 in context "
        r"'Get/Nav\(R\)' \(probability 0 under its leaf model, which reaches leaf states 2 from there\)"
    )
    with pytest.raises(DemonstrationError, match=nav_msg):
        Demonstrations.from_stacks(h, [STACK_TRAJ, jump], probs)
    episodes = [SimpleNamespace(states=x, actions=a, stacks=k) for x, a, k in (STACK_TRAJ, jump)]
    with pytest.raises(DemonstrationError, match=nav_msg):
        Demonstrations.from_episodes(h, episodes, probs)
    with pytest.raises(
        DemonstrationError,
        match=r"trajectory 0, step 1: action 'north' at leaf state 1 cannot lead to leaf state 3",
    ):
        Demonstrations.from_arrays(h, [([0, 1, 3], ["north", "north"], ["Get/Nav(R)"] * 2)], probs)
    # Get's pickup far from the passenger (abstract 0) stays at 0: W(0, pickup, 2) = 0
    pickup_msg = (
        r"trajectory 0, step 0: action 'pickup' at leaf state 0 cannot lead to leaf state 2 in context 'Get'"
    )
    with pytest.raises(DemonstrationError, match=pickup_msg):
        Demonstrations.from_segments(h, [("Get", [0, 2], ["pickup"])], problems=probs)
    # the exemptions of validate(): a weighted segment's next states are placeholders, and a call the
    # end of the trajectory cut short never returned (Get's Nav(R) from abstract 0 "to" abstract 0,
    # where W(0, Nav(R), 0) = 0, but Nav(R) is still at flat 1 when the trajectory ends)
    weighted = Demonstrations.from_segments(h, [("Get", [0, 2], ["pickup"])], problems=probs, weights=[0.5])
    weighted.validate(probs)
    cut = Demonstrations.from_stacks(h, [([0, 1], ["north"], [("Root", "Get", "Nav(R)")])], probs)
    np.testing.assert_array_equal(cut.segments[0].states, [0, 0])
    cut.validate(probs)
    # without leaf problems nothing is checked at construction; validate() still refuses
    loose = Demonstrations.from_segments(h, [("Get", [0, 2], [0])])
    with pytest.raises(DemonstrationError, match=pickup_msg):
        loose.validate(probs)


# ---- corrupt files ------------------------------------------------------------------------------
def saved_arrays(tmp_path):
    h = taxi_hierarchy()
    d = Demonstrations.from_stacks(h, [STACK_TRAJ, STACK_TRAJ], leaf_problems(h))
    f = tmp_path / "good.npz"
    d.save(f)
    with np.load(f) as z:
        return f, {k: z[k] for k in z.files}


def with_changes(arrays, **changes):
    out = {k: v for k, v in arrays.items() if k not in changes}
    out.update({k: v for k, v in changes.items() if v is not None})
    return out


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        (
            {"seg_context": np.array([-1, 1, 0, 1])},
            r"seg_context\[0\] = -1 is not a context index in \[0, 10\)",
        ),
        (
            {"seg_context": np.array([0, 10, 0, 1])},
            r"seg_context\[1\] = 10 is not a context index in \[0, 10\)",
        ),
        (
            {"seg_trajectory": np.array([0, 0, 1, 2])},
            r"seg_trajectory\[3\] = 2 is not a trajectory index in \[0, 2\)",
        ),
        # the file: two copies of STACK_TRAJ, segments Get (2 pairs, 3 states), Get/Nav(R) (3, 4):
        # 10 actions, 14 states
        ({"seg_length": np.array([0, 3, 2, 3])}, r"segment 0 has length 0; a segment holds 1 to 10 actions"),
        (
            {"seg_length": np.array([1, 3, 2, 2])},
            r"the segment lengths need 12 entries of 'states'; it has 14",
        ),
        (
            {"seg_length": np.array([1, 2, 1])},
            r"seg_context, seg_trajectory and seg_length must have one entry per segment; got 4, 4 and 3",
        ),
        (
            {"actions": np.array([0, 0, 1, 0, 0])},
            r"the segment lengths need 10 entries of 'actions'; it has 5",
        ),
        (
            {"states": np.zeros(10)},
            r"array 'states' must be a 1-d array of integer dtype; got shape \(10,\), dtype float64",
        ),
        (
            {"steps": np.zeros((2, 5), np.int64)},
            r"array 'steps' must be a 1-d array of integer dtype; got shape \(2, 5\)",
        ),
        ({"n_trajectories": np.array([2])}, r"array 'n_trajectories' must be a scalar of integer dtype"),
        ({"labels": np.array([1, 2])}, r"array 'labels' must be a 1-d array of string dtype"),
        ({"steps": None}, r"array 'steps' is missing"),
        ({"hierarchy": np.array("{not json")}, r"bad hierarchy description"),
        (
            {"hierarchy": np.array('{"variables": [["x", []]]}')},
            r"bad hierarchy description: variable 'x' has no values",
        ),
        ({"labels": np.array(["Get"])}, r"context labels do not match its hierarchy"),
    ],
)
def test_load_refuses_inconsistent_arrays(tmp_path, changes, match):
    _, arrays = saved_arrays(tmp_path)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **with_changes(arrays, **changes))
    with pytest.raises(DemonstrationError, match=r"bad\.npz'?: " + match) as info:
        Demonstrations.load(bad)
    assert isinstance(info.value, ValueError) and isinstance(info.value, CHIRLError)


def test_load_refuses_truncated_and_corrupt_files(tmp_path):
    good, arrays = saved_arrays(tmp_path)
    assert Demonstrations.load(good).n_pairs() == 10  # the baseline file is fine: 2 x (2 + 3) pairs
    data = good.read_bytes()
    cases = {
        "truncated.npz": data[: len(data) // 2],  # a zip without its central directory
        "junk.npz": b"these are not the bytes of a zip file" * 4,
        "empty.npz": b"",
    }
    # a flipped stretch inside a compressed member: zlib cannot inflate it
    member = data.index(b"states.npy") + 40
    cases["flipped.npz"] = (
        data[:member] + bytes(b ^ 0xFF for b in data[member : member + 24]) + data[member + 24 :]
    )
    for name, content in cases.items():
        f = tmp_path / name
        f.write_bytes(content)
        with pytest.raises(
            DemonstrationError, match=rf"{name}'?: not a readable demonstrations file|{name}' is not a chirl"
        ):
            Demonstrations.load(f)
    # an uncompressed file cut inside its last member
    raw = tmp_path / "raw.npz"
    np.savez(raw, **arrays)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(raw.read_bytes()[:-200])
    with pytest.raises(DemonstrationError, match=r"cut\.npz'?: not a readable demonstrations file"):
        Demonstrations.load(cut)
    with pytest.raises(FileNotFoundError):
        Demonstrations.load(tmp_path / "missing.npz")


# ---- the imitation library's trajectories ---------------------------------------------------------
def test_imitation_round_trip_with_the_fallback_dataclass():
    import dataclasses

    h = taxi_hierarchy()
    probs = leaf_problems(h)
    d = Demonstrations.from_stacks(h, [STACK_TRAJ, STACK_TRAJ], probs)
    trajs = d.to_imitation(probs)
    assert len(trajs) == len(d) == 4
    if not _has_imitation():
        assert all(isinstance(t, ImitationTrajectory) for t in trajs)
        with pytest.raises(dataclasses.FrozenInstanceError):
            trajs[0].terminal = False  # type: ignore[misc]  # frozen, as imitation's
    get = trajs[0]
    assert [f.name for f in dataclasses.fields(get)][:4] == ["obs", "acts", "infos", "terminal"]
    np.testing.assert_array_equal(get.obs, [0, 1, 2])  # leaf states of Get
    np.testing.assert_array_equal(get.acts, [1, 0])  # Nav(R), pickup
    assert list(get.infos) == [
        {"context": "Get", "chirl_trajectory": 0, "chirl_step": 0, "chirl_next_step": 3},
        {"context": "Get", "chirl_trajectory": 0, "chirl_step": 3, "chirl_next_step": 4},
    ]
    assert get.terminal and trajs[1].terminal  # Get ends in passenger-in-taxi, Nav(R) on its target
    assert all(t.terminal for t in d.to_imitation())  # without problems: a segment ends where it returned
    back = Demonstrations.from_imitation(h, trajs, probs)  # labels and steps from the infos
    _same(back, d)
    # labels given instead of read, and infos without the chirl_* records: flat trajectories
    flat = Demonstrations.from_imitation(
        h,
        [ImitationTrajectory(np.array([0, 1, 2, 5, 4]), np.array([0, 0, 1, 1]), None, False)],
        probs,
        labels=[["Get/Nav(R)", "Get/Nav(R)", "Get", "Get/Nav(R)"]],
    )
    _same(
        flat,
        Demonstrations.from_arrays(
            h, [([0, 1, 2, 5, 4], [0, 0, 1, 1], ["Get/Nav(R)", "Get/Nav(R)", "Get", "Get/Nav(R)"])], probs
        ),
    )
    one = Demonstrations.from_imitation(h, [trajs[1]], probs, labels=["Get/Nav(R)"])
    assert [s.context.label for s in one] == ["Get/Nav(R)"]
    with pytest.raises(DemonstrationError, match="trajectory 0: no infos to read context labels from"):
        Demonstrations.from_imitation(
            h, [ImitationTrajectory(np.array([0, 1]), np.array([0]), None, True)], probs
        )
    with pytest.raises(DemonstrationError, match="trajectory 0: expected an imitation Trajectory"):
        Demonstrations.from_imitation(h, [("not", "one")], probs)
    with pytest.raises(DemonstrationError, match="one more observation than actions"):
        ImitationTrajectory(np.array([0, 1]), np.array([0, 0]), None, True)
    with pytest.raises(DemonstrationError, match="1 labels for 2 trajectories"):
        Demonstrations.from_imitation(h, trajs[:2], probs, labels=["Get"])


def _has_imitation():
    try:
        import imitation.data.types  # noqa: F401
    except ImportError:
        return False
    return True


def _same(a, b):
    assert a.n_trajectories == b.n_trajectories and len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.context == y.context and x.trajectory == y.trajectory
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.steps, y.steps)
