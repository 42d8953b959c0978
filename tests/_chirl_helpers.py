"""Shared builders for the chirl tests: GoalNav leaf problems and expert demonstrations."""

from __future__ import annotations

import numpy as np

from chirl import ContextHierarchy, Demonstrations, LeafProblem
from chirl._maxent import state_reward_model
from hmdp.domains import goalnav
from hmdp.solvers import value_iteration
from tests._execution_helpers import taxi_graph as taxi_graph  # re-export: the one hand-written Taxi graph


def taxi_hierarchy() -> ContextHierarchy:
    return ContextHierarchy(
        {"Get": ["Get"], "Put": ["Put"], "Nav": ["R", "G", "Y", "B"]},
        [("Get", "Nav"), ("Put", "Nav")],
        ends=["Get", "Put", "Nav"],
    )


def goalnav_hierarchy() -> ContextHierarchy:
    return ContextHierarchy({"destination": ["R", "G", "Y", "B"]})


def goalnav_problems(hierarchy: ContextHierarchy) -> list[LeafProblem]:
    """One leaf per destination on the 25 cells; flat GoalNav states (row, col, destination) map in."""
    views = goalnav.views()
    true = goalnav.destination_rewards()
    flat = goalnav.make_mdp()
    codes = flat.space.decode()  # (100, 3): row, col, destination code
    feats = np.eye(25)
    out = []
    for k, (d, v) in enumerate(views.items()):
        smap = np.where(codes[:, 2] == k, codes[:, 0] * 5 + codes[:, 1], -1).astype(np.int64)
        out.append(
            LeafProblem(
                hierarchy.context(f"destination({d})"),
                v.mdp.to_smdp(),
                feats,
                tuple(v.mdp.actions),
                state_map=smap,
                true_reward=true[d],
                initial=v.mdp.initial,
            )
        )
    return out


def rollout(model, policy, start, rng, max_steps=100):
    """Sample a trajectory of a deterministic policy on an SMDP (weights / row sums as probabilities)."""
    W = model.weight_matrix().tocsr()
    A = model.n_actions
    s = int(start)
    st, ac = [s], []
    for _ in range(max_steps):
        if model.terminal[s]:
            break
        a = int(policy[s])
        row = W.getrow(s * A + a)
        p = row.data / row.data.sum()
        s = int(rng.choice(row.indices, p=p))
        st.append(s)
        ac.append(a)
    return st, ac


def goalnav_demos(hierarchy, problems, n_per_context=4, seed=0) -> Demonstrations:
    rng = np.random.default_rng(seed)
    segs = []
    for p in problems:
        pol = value_iteration(state_reward_model(p.model, p.true_reward), tol=1e-10).policy
        for _ in range(n_per_context):
            while True:
                s0 = int(rng.choice(p.n_states, p=p.start_distribution()))
                st, ac = rollout(p.model, pol, s0, rng)
                if ac:
                    break
            segs.append((p.context, st, ac))
    return Demonstrations.from_segments(hierarchy, segs, problems=problems)


def taxi_features(space, abstraction, states, terminal=None):
    """One-hot (row, col, passenger, destination) with an extra IGNORE slot for abstracted variables.

    Where ``terminal`` (bool per state) is set, nothing is ignored: an exit of Put differs from the
    active state at the same cell only in the dropped passenger variable.
    """
    cols = space.decode(np.asarray(states, dtype=np.int64))
    keep_all = np.zeros(len(states), dtype=bool) if terminal is None else np.asarray(terminal, dtype=bool)
    blocks = []
    for k, var in enumerate(space.variables):
        if var.name in ("row", "col"):
            blocks.append(np.eye(var.size)[cols[:, k]])
            continue
        oh = np.zeros((len(states), var.size + 1))
        if abstraction is None or var.name in abstraction:
            oh[np.arange(len(states)), cols[:, k]] = 1.0
        else:
            oh[keep_all, cols[keep_all, k]] = 1.0
            oh[~keep_all, -1] = 1.0
        blocks.append(oh)
    return np.concatenate(blocks, axis=1)
