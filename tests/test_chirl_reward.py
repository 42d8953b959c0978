"""ModularReward: eq. 4 composition, parameter sharing exactly as the DAG says, batching, penalty."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from chirl import BatchedMLP, ContextHierarchy, ModularReward, ModuleFactory, RewardModel
from tests._chirl_helpers import taxi_hierarchy


def grads_by_module(model: ModularReward):
    out = {}
    for name, block in model.blocks.items():
        out[name] = [None if p.grad is None else p.grad.clone() for p in block.parameters()]
    return out


@pytest.mark.parametrize("label", [c.label for c in taxi_hierarchy().contexts])
def test_gradient_touches_only_the_path(label):
    h = taxi_hierarchy()
    m = ModularReward(h, 4, width=8, seed=0, device="cpu")
    ctx = h.context(label)
    x = torch.randn(25, 4, generator=torch.Generator().manual_seed(1))
    m.zero_grad()
    m(x, ctx).sum().backward()
    on_path = set(m.path_modules(ctx))
    assert on_path == {"root", *ctx.path, f"leaf:{ctx.path[-1]}"}
    for name, block in m.blocks.items():
        for p in block.parameters():
            g = p.grad
            if name not in on_path:
                assert g is None or torch.count_nonzero(g) == 0, (label, name)
                continue
            assert g is not None and torch.count_nonzero(g) > 0, (label, name)
            if name in ctx.path:  # only the parameter set of this context's value
                v = h.value_index(name, ctx.values[ctx.path.index(name)])
                others = torch.cat([g[:v], g[v + 1 :]]) if g.shape[0] > 1 else g[:0]
                assert torch.count_nonzero(others) == 0
                assert torch.count_nonzero(g[v]) > 0


def test_composition_is_eq4_and_shared_modules_are_shared():
    h = taxi_hierarchy()
    m = ModularReward(h, 4, width=6, root_hidden=(), seed=3, device="cpu", dtype=torch.float64)
    x = torch.randn(7, 4, dtype=torch.float64)

    def layer(block, v, z, final):
        w, b = block.weights[0][v], block.biases[0][v]
        y = z @ w + b
        return y if final else torch.relu(y)

    def manual(ctx):
        z = layer(m.blocks["root"], 0, x, False)
        for node, val in ctx.items():
            z = layer(m.blocks[node], h.value_index(node, val), z, False)
        return layer(m.blocks[f"leaf:{ctx.path[-1]}"], 0, z, True).squeeze(-1)

    ctxs = list(h.contexts)
    batched = m(x, ctxs)
    for b, c in enumerate(ctxs):
        torch.testing.assert_close(batched[b], manual(c))
        torch.testing.assert_close(m(x, c), manual(c))
    # Get/Nav(R) and Put/Nav(R) share root, Nav[R] and leaf:Nav but not Get vs Put
    a, b2 = h.context("Get/Nav(R)"), h.context("Put/Nav(R)")
    assert set(m.path_modules(a)) & set(m.path_modules(b2)) == {"root", "Nav", "leaf:Nav"}
    assert not torch.allclose(m(x, a), m(x, b2))


def test_stacked_features_and_errors():
    h = taxi_hierarchy()
    m = ModularReward(h, 4, seed=0, device="cpu")
    x = torch.randn(3, 10, 4)
    ctxs = [h.context("Get/Nav(R)"), h.context("Get/Nav(G)"), h.context("Put")]
    r = m(x, ctxs)
    assert r.shape == (3, 10)
    for b, c in enumerate(ctxs):
        torch.testing.assert_close(r[b], m(x[b], c))
    with pytest.raises(ValueError, match=r"features must have shape"):
        m(torch.randn(10, 5), ctxs)
    # a shared (n, d) matrix (the root module runs once) equals the same rows stacked per context,
    # values and gradients
    shared = torch.randn(10, 4)
    r_shared = m(shared, ctxs)
    r_stack = m(shared.expand(3, -1, -1).clone(), ctxs)
    torch.testing.assert_close(r_shared, r_stack)
    g_shared = torch.autograd.grad(r_shared.sum(), list(m.parameters()), allow_unused=True)
    g_stack = torch.autograd.grad(
        m(shared.expand(3, -1, -1).clone(), ctxs).sum(), list(m.parameters()), allow_unused=True
    )
    for a, b in zip(g_shared, g_stack, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b)


def test_penalty_counts_each_context_path():
    h = taxi_hierarchy()
    m = ModularReward(h, 4, width=5, seed=0, device="cpu", dtype=torch.float64)
    l1, l2 = 1e-3, 0.8
    ctxs = [h.context("Get/Nav(R)"), h.context("Put/Nav(R)"), h.context("Get")]
    expected = torch.zeros((), dtype=torch.float64)
    for c in ctxs:
        for name in m.path_modules(c):
            v = h.value_index(name, c.values[c.path.index(name)]) if name in c.path else 0
            for p in m.blocks[name].parameters():
                expected = expected + l1 * p[v].abs().sum() + 0.5 * l2 * (p[v] ** 2).sum()
    torch.testing.assert_close(m.penalty(ctxs, l1, l2), expected)
    # its gradient is l1 sign(theta) + l2 theta per use
    m.zero_grad()
    m.penalty([h.context("Put")], l1, l2).backward()
    w = m.blocks["Put"].weights[0]
    torch.testing.assert_close(w.grad, l1 * torch.sign(w.detach()) + l2 * w.detach())


class LinearPerValue(nn.Module):
    def __init__(self, n_values, fan_in, fan_out):
        super().__init__()
        self.weight = nn.Parameter(torch.full((n_values, fan_in, fan_out), 0.1))

    def forward(self, x, value):
        return torch.bmm(x, self.weight[value])


class LinearFactory:
    def __call__(self, name, *, n_values, in_features, out_features, final):
        return LinearPerValue(n_values, in_features, out_features)


def test_custom_module_factory():
    fac = LinearFactory()
    assert isinstance(fac, ModuleFactory)
    h = ContextHierarchy({"destination": ["R", "G"]})
    m = ModularReward(h, 3, width=2, factory=fac, device="cpu")
    x = torch.ones(4, 3)
    # root: 3 * 0.1 = 0.3 per unit; node: 2 * 0.3 * 0.1 = 0.06; leaf: 2 * 0.06 * 0.1 = 0.012
    torch.testing.assert_close(m(x, h.context("destination(G)")), torch.full((4,), 0.012))
    assert isinstance(m.blocks["destination"], LinearPerValue)


def test_device_dtype_seed():
    h = taxi_hierarchy()
    a = ModularReward(h, 4, seed=7)
    b = ModularReward(h, 4, seed=7)
    c = ModularReward(h, 4, seed=8)
    expected = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert a.device.type == expected.type and a.dtype == torch.float32
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters(), strict=True))
    d = ModularReward(h, 4, dtype=torch.float64, device="cpu")
    assert d.dtype == torch.float64 and d.device == torch.device("cpu")
    assert isinstance(a, RewardModel)
    assert isinstance(a.blocks["Nav"], BatchedMLP) and a.blocks["Nav"].weights[0].shape[0] == 4


class ScaledPerValue(nn.Module):
    """Per-value weights, a shared scale (first dimension not n_values) and, when asked, its own penalty."""

    def __init__(self, n_values, fan_in, fan_out, own_penalty):
        super().__init__()
        g = torch.Generator().manual_seed(n_values * 100 + fan_in * 10 + fan_out)
        self.weight = nn.Parameter(torch.randn(n_values, fan_in, fan_out, generator=g, dtype=torch.float64))
        self.scale = nn.Parameter(torch.randn(fan_out + 7, generator=g, dtype=torch.float64))
        if own_penalty:
            self.penalty = self._own_penalty

    def forward(self, x, value):
        return torch.bmm(x, self.weight[value]) * self.scale[: self.weight.shape[2]].abs()

    def _own_penalty(self, counts, l1, l2):
        return 3.0 * counts.sum() * (self.weight**2).sum()


def _reference_penalty(m, ctxs, l1, l2):
    """The penalty term by term: every parameter set on every context's path, one at a time."""
    total = torch.zeros((), dtype=torch.float64)
    for c in ctxs:
        for name in m.path_modules(c):
            block = m.blocks[name]
            n_values = len(m.hierarchy.values(name)) if name in c.path else 1
            v = m.hierarchy.value_index(name, c.values[c.path.index(name)]) if name in c.path else 0
            if hasattr(block, "penalty"):
                total = total + block.penalty(torch.eye(n_values, dtype=torch.float64)[v], l1, l2)
                continue
            for p in block.parameters():
                q = p[v] if p.shape[0] == n_values else p
                total = total + l1 * q.abs().sum() + 0.5 * l2 * (q**2).sum()
    return total


@settings(max_examples=25, deadline=None)
@given(
    picks=st.lists(st.integers(0, 9), min_size=1, max_size=12),
    own=st.sets(st.sampled_from(["root", "Nav", "Get", "leaf:Nav"])),
    l1=st.floats(0.0, 2.0),
    l2=st.floats(0.0, 2.0),
)
def test_penalty_matches_term_by_term_reference(picks, own, l1, l2):
    """Value and gradient of the flat penalty equal the per-parameter sum, for any multiset of contexts.

    Modules mix per-value parameters, a shared parameter and (for ``own``) their own ``penalty``.
    """

    def factory(name, *, n_values, in_features, out_features, final):
        return ScaledPerValue(n_values, in_features, out_features, name in own)

    h = taxi_hierarchy()
    m = ModularReward(h, 3, width=4, factory=factory, device="cpu", dtype=torch.float64)
    ctxs = [h.contexts[i % len(h.contexts)] for i in picks]
    got = m.penalty(ctxs, l1, l2)
    want = _reference_penalty(m, ctxs, l1, l2)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    params = list(m.parameters())
    g_got = torch.autograd.grad(got, params, allow_unused=True)
    g_want = torch.autograd.grad(want, params, allow_unused=True)
    for a, b in zip(g_got, g_want, strict=True):
        a = torch.zeros(()) if a is None else a
        b = torch.zeros(()) if b is None else b
        torch.testing.assert_close(a.expand_as(b) if a.dim() == 0 else a, b, rtol=1e-12, atol=1e-12)


def _jct_like_hierarchy() -> ContextHierarchy:
    """Two per-value levels (rule -> intention) and a one-value branch ending early."""
    return ContextHierarchy(
        {"rule": ["RS", "LS"], "intention": ["ST", "TL", "TR"], "park": ["P"]},
        [("rule", "intention")],
        ends=["intention", "park"],
    )


def _manual_reward(m, x, ctx):
    """Eq. 4 one context at a time with the modules' own call (the reference for forward_groups)."""
    zero = torch.zeros(1, dtype=torch.long)
    z = m.blocks["root"](x.unsqueeze(0), zero)
    for node, val in ctx.items():
        v = torch.full((1,), m.hierarchy.value_index(node, val), dtype=torch.long)
        z = m.blocks[node](z, v)
    return m.blocks[f"leaf:{ctx.path[-1]}"](z, zero)[0, :, 0]


@settings(max_examples=30, deadline=None)
@given(
    which=st.sampled_from(["taxi", "jct"]),
    spec=st.lists(
        st.tuples(
            st.integers(1, 6),  # rows
            st.booleans(),  # stacked features (B, n, d) instead of shared (n, d)
            st.lists(st.integers(0, 20), min_size=1, max_size=5),  # contexts (with repeats)
        ),
        min_size=1,
        max_size=4,
    ),
    seed=st.integers(0, 2**16),
    pool=st.sampled_from([0, 2, 5]),
)
def test_forward_groups_is_eq4_for_any_grouping(which, spec, seed, pool):
    """Values and parameter gradients equal the per-context composition, for any mix of groups.

    Groups repeat contexts, share prefixes (Get vs Get/Nav(t)), mix row counts, and use shared or
    stacked features; a repeated feature matrix across groups is allowed too. With ``pool`` > 0
    every feature row is one of ``pool`` rows, so rows repeat within and across matrices (the
    encoder then runs on the distinct rows only).
    """
    h = taxi_hierarchy() if which == "taxi" else _jct_like_hierarchy()
    m = ModularReward(h, 3, width=4, hidden=(5,), seed=seed % 97, device="cpu", dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    rows_of = torch.randn(max(pool, 1), 3, generator=g, dtype=torch.float64)

    def feats(*shape):
        if pool == 0:
            return torch.randn(*shape, 3, generator=g, dtype=torch.float64)
        return rows_of[torch.randint(pool, shape, generator=g)]

    shared_x = feats(4)
    groups, refs = [], []
    for rows, stacked, picks in spec:
        ctxs = [h.contexts[i % len(h.contexts)] for i in picks]
        if stacked:
            x = feats(len(ctxs), rows)
            refs.append([(x[b], c) for b, c in enumerate(ctxs)])
        else:
            x = shared_x if rows == 4 else feats(rows)
            refs.append([(x, c) for c in ctxs])
        groups.append((x, ctxs))
    got = m.forward_groups(groups)
    again = m.forward_groups(groups)  # the distinct rows come from the model's cache now
    for a, b in zip(got, again, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    want = [torch.stack([_manual_reward(m, x, c) for x, c in ref]) for ref in refs]
    weights = [torch.randn(w.shape, generator=g, dtype=torch.float64) for w in want]
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    params = list(m.parameters())
    loss_got = sum((a * w).sum() for a, w in zip(got, weights, strict=True))
    loss_want = sum((b * w).sum() for b, w in zip(want, weights, strict=True))
    g_got = torch.autograd.grad(loss_got, params, allow_unused=True)
    g_want = torch.autograd.grad(loss_want, params, allow_unused=True)
    for a, b in zip(g_got, g_want, strict=True):
        if a is None or b is None:
            assert a is None and b is None
        else:
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_forward_groups_sees_features_changed_in_place():
    """The cache of distinct feature rows follows an in-place change of the features."""
    h = taxi_hierarchy()
    m = ModularReward(h, 3, width=4, seed=1, device="cpu", dtype=torch.float64)
    x = torch.tensor([[0.0, 1.0, 2.0]] * 5 + [[1.0, 0.0, 0.0]], dtype=torch.float64)
    ctxs = list(h.contexts[:3])
    first = m.forward_groups([(x, ctxs)])[0]
    torch.testing.assert_close(first, torch.stack([_manual_reward(m, x, c) for c in ctxs]))
    assert len(m._unique) == 1 and next(iter(m._unique.values()))[2] is not None  # the rows repeat
    x[2] = torch.tensor([3.0, -1.0, 0.5], dtype=torch.float64)  # in place: a new distinct row
    second = m.forward_groups([(x, ctxs)])[0]
    torch.testing.assert_close(second, torch.stack([_manual_reward(m, x, c) for c in ctxs]))
    assert not torch.allclose(first[:, 2], second[:, 2])


def test_forward_groups_default_loops_over_forward():
    """A RewardModel without its own forward_groups gets one forward call per group."""

    class Linear(RewardModel):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.arange(3, dtype=torch.float64))
            self.calls = 0

        def forward(self, features, contexts):
            self.calls += 1
            x = features if features.dim() == 3 else features.expand(len(contexts), -1, -1)
            return x @ self.w

    lin = Linear()
    h = taxi_hierarchy()
    x1, x2 = torch.ones(2, 3, dtype=torch.float64), torch.ones(3, 2, 3, dtype=torch.float64)
    out = lin.forward_groups([(x1, [h.contexts[0]]), (x2, list(h.contexts[:3]))])
    assert lin.calls == 2 and out[0].shape == (1, 2) and out[1].shape == (3, 2)
    torch.testing.assert_close(out[1], torch.full((3, 2), 3.0, dtype=torch.float64))
