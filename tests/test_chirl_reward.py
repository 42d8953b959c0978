"""ModularReward: eq. 4 composition, parameter sharing exactly as the DAG says, batching, penalty."""

from __future__ import annotations

import pytest
import torch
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
