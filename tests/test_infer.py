"""infer_contexts: forward-backward against brute-force enumeration of every stack sequence."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chirl import ContextHierarchy, DemonstrationError, LeafProblem, infer_contexts
from chirl._infer import soft_log_policies
from hmdp import SMDP

PRIMS = ("p0", "p1", "p2")


# ---- a small task graph, duck-typed (paths, subtask(name).children / .terminal, mdp) -----------------
def fake_graph(children, terminal, available):
    subs = {
        name: SimpleNamespace(children=tuple(kids), terminal=terminal[name])
        for name, kids in children.items()
    }
    S = available.shape[0]
    mdp = SimpleNamespace(actions=PRIMS, n_actions=len(PRIMS), n_states=S, available=available)

    def paths():
        out, todo = [], [("Root",)]
        while todo:
            p = todo.pop(0)
            out.append(p)
            todo.extend((*p, k) for k in subs[p[-1]].children if k in subs)
        return out

    return SimpleNamespace(mdp=mdp, paths=paths, subtask=lambda n: subs[n], root=SimpleNamespace(name="Root"))


HIER = ContextHierarchy({"A": ["A"], "B": ["B"], "C": ["C"]}, [("A", "C"), ("B", "C")], ends=["A", "B", "C"])


def leaf(ctx, kids, S, with_map):
    W = sp.csr_matrix((S * len(kids), S))
    model = SMDP.from_arrays(W, np.zeros((S, len(kids))))
    smap = np.arange(S, dtype=np.int64) if with_map else None
    return LeafProblem(HIER.context(ctx), model, np.eye(S), tuple(kids), state_map=smap)


@st.composite
def instances(draw):
    S = draw(st.integers(2, 4))
    use_b = draw(st.booleans())
    deep = draw(st.booleans())  # A and B call C (three levels)
    root_prim = draw(st.booleans())
    children = {
        "Root": ["A", *(["B"] if use_b else []), *(["p0"] if root_prim else [])],
        "A": [*(["C"] if deep else []), "p0", "p1"],
        "B": [*(["C"] if deep else []), "p1", "p2"],
        "C": ["p0", "p2"],
    }
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    terminal = {n: rng.random(S) < 0.3 for n in ("A", "B", "C")}
    terminal["Root"] = np.zeros(S, dtype=bool)
    available = rng.random((S, 3)) < 0.85
    graph = fake_graph(children, terminal, available)
    paths = graph.paths()
    kids_of = {p: children[p[-1]] for p in paths}
    problems, policy = [], {}
    for p in paths[1:]:
        label = "/".join(p[1:])
        kids = kids_of[p]
        problems.append(leaf(label, kids, S, with_map=True))
        logits = rng.normal(size=(S, len(kids))) * 1.5
        logits[rng.random((S, len(kids))) < 0.15] = -np.inf  # some unavailable choices
        m = np.max(logits, axis=1, keepdims=True)
        m = np.where(np.isfinite(m), m, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            lp = logits - (m + np.log(np.exp(logits - m).sum(axis=1, keepdims=True)))
        policy[HIER.context(label)] = np.where(np.isnan(lp), -np.inf, lp)
    T = draw(st.integers(1, 4))
    states = rng.integers(S, size=T + 1)
    actions = rng.integers(3, size=T)
    return graph, paths, kids_of, problems, policy, states, actions


def brute_force(graph, paths, kids_of, policy, states, actions):
    """Enumerate every sequence of stacks; simulate call and return directly."""
    prim_stacks = [p for p in paths if any(k in PRIMS for k in kids_of[p])]
    T = len(actions)

    def term(name, s):
        return bool(graph.subtask(name).terminal[s])

    def callable_(kid, s):
        return bool(graph.mdp.available[s, PRIMS.index(kid)]) if kid in PRIMS else not term(kid, s)

    def logpi(path, kid, s):
        if not callable_(kid, s):
            return -math.inf
        if len(path) == 1:  # the root is not a context: uniform over callable children
            n = sum(callable_(k, s) for k in kids_of[path])
            return -math.log(n)
        lp = policy[HIER.context("/".join(path[1:]))]
        return float(lp[s, kids_of[path].index(kid)])

    logps, seqs, decisions = [], [], []
    for seq in itertools.product(prim_stacks, repeat=T):
        total, dec, d = 0.0, [], ("Root",)
        for t, z in enumerate(seq):
            s = int(states[t])
            if t > 0:
                prev = seq[t - 1]
                hit = [i for i, name in enumerate(prev) if term(name, s)]
                if hit and hit[0] == 0:
                    total = -math.inf
                    break
                d = prev[: hit[0]] if hit else prev
            if z[: len(d)] != d:
                total = -math.inf
                break
            for j in range(len(d) - 1, len(z) - 1):
                total += logpi(z[: j + 1], z[j + 1], s)
                dec.append((z[: j + 1], t, z[j + 1]))
            a = PRIMS[int(actions[t])]
            total += logpi(z, a, s) if a in kids_of[z] else -math.inf
            dec.append((z, t, a))
        logps.append(total)
        seqs.append(seq)
        decisions.append(dec)
    logps = np.array(logps)
    return prim_stacks, seqs, logps, decisions


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_forward_backward_equals_enumeration(inst):
    graph, paths, kids_of, problems, policy, states, actions = inst
    prim_stacks, seqs, logps, decisions = brute_force(graph, paths, kids_of, policy, states, actions)
    traj = [(states.tolist(), actions.tolist())]
    if not np.isfinite(logps).any():
        with pytest.raises(DemonstrationError, match="trajectory 0"):
            infer_contexts(graph, traj, policy, problems=problems, hierarchy=HIER)
        return
    post = infer_contexts(graph, traj, policy, problems=problems, hierarchy=HIER)
    m = logps.max()
    ll = m + math.log(np.exp(logps - m).sum())
    assert post.log_likelihood[0] == pytest.approx(ll, rel=1e-10, abs=1e-10)
    p = np.exp(logps - ll)
    T = len(actions)
    want = np.zeros((T, len(prim_stacks)))
    for seq, w in zip(seqs, p, strict=True):
        for t, z in enumerate(seq):
            want[t, prim_stacks.index(z)] += w
    order = [post.latent.index(z) for z in prim_stacks]
    np.testing.assert_allclose(post.marginals[0][:, order], want, atol=1e-10)
    # expected decision counts of every context frame
    counts = {}
    for dec, w in zip(decisions, p, strict=True):
        if w == 0:
            continue
        for path, t, kid in dec:
            if len(path) > 1:
                key = ("/".join(path[1:]), t, kid)
                counts[key] = counts.get(key, 0.0) + w
    got = {}
    for ctx, arr in post.counts[0].items():
        prob = post.problems[ctx]
        for t, j in zip(*np.nonzero(arr), strict=True):
            got[(ctx.label, int(t), prob.actions[j])] = float(arr[t, j])
    keys = set(counts) | set(got)
    for k in keys:
        assert got.get(k, 0.0) == pytest.approx(counts.get(k, 0.0), abs=1e-10), k
    # the weighted demonstrations carry exactly those counts
    demos = post.demonstrations(min_weight=0.0)
    assert demos.total_weight() == pytest.approx(sum(counts.values()), abs=1e-9)


def test_episode_fixed_contexts_are_a_product_of_policies():
    h = ContextHierarchy({"goal": ["x", "y", "z"]})
    S, A = 4, 2
    model = SMDP.from_arrays(sp.csr_matrix((S * A, S)), np.zeros((S, A)))
    probs = [LeafProblem(c, model, np.eye(S), ("l", "r"), state_map=np.arange(S)) for c in h.contexts]
    rng = np.random.default_rng(0)
    pol = {}
    for c in h.contexts:
        x = rng.normal(size=(S, A))
        pol[c] = x - np.log(np.exp(x).sum(axis=1, keepdims=True))
    traj = ([0, 1, 2, 3, 0], ["l", "r", "r", "l"])
    prior = np.array([0.5, 0.3, 0.2])
    post = infer_contexts(h, [traj], pol, problems=probs, prior=prior)
    a = np.array([0, 1, 1, 0])
    s = np.array([0, 1, 2, 3])
    score = np.log(prior) + np.array([pol[c][s, a].sum() for c in h.contexts])
    want = np.exp(score - np.logaddexp.reduce(score))
    np.testing.assert_allclose(post.marginals[0], np.broadcast_to(want, (4, 3)), atol=1e-12)
    assert post.log_likelihood[0] == pytest.approx(np.logaddexp.reduce(score))
    demos = post.demonstrations()
    assert demos.total_weight() == pytest.approx(4.0)  # each step's weights sum to one
    assert len(demos) == 3 and all(len(seg) == 4 for seg in demos)  # whole trajectories, one per context
    # clamping to a label gives that context with certainty and its complete-data likelihood
    lab = infer_contexts(h, [traj], pol, problems=probs, prior=prior, labels=[["goal(y)"] * 4])
    np.testing.assert_allclose(lab.marginals[0][:, 1], 1.0)
    assert lab.log_likelihood[0] == pytest.approx(score[1])
    assert post.accuracy([["goal(x)"] * 4]) == (1.0 if want.argmax() == 0 else 0.0)


def test_errors_name_the_trajectory():
    h = ContextHierarchy({"goal": ["x", "y"]})
    S, A = 3, 2
    model = SMDP.from_arrays(sp.csr_matrix((S * A, S)), np.zeros((S, A)))
    probs = [LeafProblem(c, model, np.eye(S), ("l", "r"), state_map=np.arange(S)) for c in h.contexts]
    pol = {c: np.log(np.full((S, A), 0.5)) for c in h.contexts}
    for c in h.contexts:
        pol[c][1, 1] = -np.inf  # "r" impossible at state 1 in every context
    with pytest.raises(DemonstrationError, match="trajectory 1, step 1"):
        infer_contexts(h, [([0, 1], ["l"]), ([0, 1, 2], ["l", "r"])], pol, problems=probs)
    with pytest.raises(DemonstrationError, match="unknown action"):
        infer_contexts(h, [([0, 1], ["up"])], pol, problems=probs)
    with pytest.raises(Exception, match="problems="):
        infer_contexts(h, [([0, 1], ["l"])], pol)
    with pytest.raises(TypeError, match="ContextHierarchy or a TaskGraph"):
        infer_contexts(object(), [([0, 1], ["l"])], pol, problems=probs)


def test_soft_log_policies_are_normalised():
    h = ContextHierarchy({"goal": ["x"]})
    S, A = 3, 2
    W = np.zeros((S * A, S))
    for s in range(S):
        W[s * A, (s + 1) % S] = 0.9
        W[s * A + 1, s] = 0.9
    model = SMDP.from_arrays(sp.csr_matrix(W), np.zeros((S, A)))
    p = LeafProblem(h.contexts[0], model, np.eye(S), ("l", "r"), state_map=np.arange(S))
    lp = soft_log_policies([p], {"goal(x)": np.array([0.0, 1.0, -1.0])})[h.contexts[0]]
    np.testing.assert_allclose(np.exp(lp).sum(axis=1), 1.0, atol=1e-9)


def test_taxi_posterior_recovers_the_call_stacks():
    from chirl.tasks import TaxiTask

    task = TaxiTask()
    probs = task.problems("abstract")
    tr = task.expert_trajectories(8, 0)
    pol = soft_log_policies(probs, task.true_rewards())
    post = infer_contexts(task.graph, tr, pol, problems=probs, hierarchy=task.hierarchy)
    assert post.accuracy(tr.labels) == 1.0
    assert np.all(post.log_likelihood < 0)
    # clamped to the true labels, the expected counts are the labelled demonstrations' counts
    lab = infer_contexts(task.graph, tr, pol, problems=probs, hierarchy=task.hierarchy, labels=tr.labels)
    weighted, labelled = lab.demonstrations(), task.demonstrations(tr)
    for p in probs:
        np.testing.assert_allclose(weighted.statistics(p).counts, labelled.statistics(p).counts, atol=1e-9)
    assert lab.total_log_likelihood <= post.total_log_likelihood + 1e-9


def test_confusion_and_renamed_accuracy_on_a_tied_posterior():
    """Zero rewards: every GoalNav destination explains a trajectory equally; the guess is the first."""
    from chirl._infer import uniform_log_policies
    from chirl.tasks import GoalNavTask

    task = GoalNavTask()
    probs = task.problems("abstract")
    tr = task.expert_trajectories(6, 0)
    post = infer_contexts(task.hierarchy, tr, uniform_log_policies(probs), problems=probs)
    names, counts = post.confusion(tr.labels)
    assert names == tuple(c.label for c in task.hierarchy.contexts)
    per_true = np.array([sum(lab == n for labs in tr.labels for lab in labs) for n in names])
    assert counts[:, 0].tolist() == per_true.tolist() and counts[:, 1:].sum() == 0
    assert post.accuracy(tr.labels) == pytest.approx(per_true[0] / tr.n_pairs)
    assert post.renamed_accuracy(tr.labels) == pytest.approx(per_true.max() / tr.n_pairs)
    _, sub = post.confusion(tr.labels, [1])
    assert sub.sum() == len(tr.actions[1])
