"""CHIRL on GoalNav: learning reaches an EVD bound, seeds repeat, checkpoints resume, models plug in."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from chirl import CHIRL, CHIRLError, Context, RewardModel
from chirl._errors import CheckpointError, CHIRLTypeError, ConfigError
from chirl.metrics import leaf_evd
from tests._chirl_helpers import goalnav_demos, goalnav_hierarchy, goalnav_problems


@pytest.fixture(scope="module")
def goalnav():
    h = goalnav_hierarchy()
    probs = goalnav_problems(h)
    demos = goalnav_demos(h, probs, n_per_context=4, seed=0)
    return h, probs, demos


def test_goalnav_end_to_end_reaches_evd_bound(goalnav):
    _, probs, demos = goalnav
    learner = CHIRL(probs, demos, seed=0, eval_every=10)
    t0 = time.perf_counter()
    res = learner.fit(40, progress=False)
    elapsed = time.perf_counter() - t0
    assert res.epochs == 40 and len(res.history) == 40
    first, last = res.history[0], res.history[-1]
    assert last.nll < 0.2 * first.nll
    # recorded bound: every destination's leaf EVD under 1% of the random policy's (measured: ~1e-10)
    for c, r in learner.rewards().items():
        e = leaf_evd(learner.problems[c], r)
        assert e.fraction < 0.01, (c.label, e)
        assert e.normalized < 0.002
    assert last.evd is not None and last.evd < 0.05
    assert res.evds[9] == pytest.approx(res.history[9].evd)
    assert np.isnan(res.evds[0])
    assert elapsed < 30


def test_same_seed_same_run_and_sampled_contexts(goalnav):
    _, probs, demos = goalnav
    runs = []
    for seed in (3, 3, 4):
        learner = CHIRL(probs, demos, seed=seed, contexts_per_epoch=2, eval_every=0)
        res = learner.fit(5, progress=False)
        runs.append((res, learner))
    (a, la), (b, lb), (c, _) = runs
    assert [r.contexts for r in a.history] == [r.contexts for r in b.history]
    assert all(len(r.contexts) == 2 for r in a.history)
    for x, y in zip(la.model.parameters(), lb.model.parameters(), strict=True):
        assert torch.equal(x, y)
    assert [r.loss for r in a.history] == [r.loss for r in b.history]
    assert [r.loss for r in a.history] != [r.loss for r in c.history]


def test_checkpoint_and_resume_continue_exactly(goalnav, tmp_path):
    _, probs, demos = goalnav
    straight = CHIRL(probs, demos, seed=1, contexts_per_epoch=3, eval_every=0)
    straight.fit(6, progress=False)
    first = CHIRL(probs, demos, seed=1, contexts_per_epoch=3, eval_every=0)
    first.fit(3, progress=False, checkpoint=tmp_path / "ckpt")
    resumed = CHIRL.resume(tmp_path / "ckpt", probs, demos)
    assert resumed.epoch == 3 and len(resumed.history) == 3
    res = resumed.fit(6, progress=False)
    assert res.epochs == 6
    assert [r.contexts for r in res.history] == [r.contexts for r in straight.history]
    assert [r.loss for r in res.history] == [r.loss for r in straight.history]
    for x, y in zip(resumed.model.parameters(), straight.model.parameters(), strict=True):
        assert torch.equal(x, y)
    assert (tmp_path / "ckpt" / "state.pt").exists() and (tmp_path / "ckpt" / "meta.json").exists()


def test_torn_checkpoint_is_refused(goalnav, tmp_path):
    """A kill between save's two files left epoch-5 weights beside epoch-2 metadata: resume refuses it."""
    _, probs, demos = goalnav
    learner = CHIRL(probs, demos, seed=1, eval_every=0)
    learner.fit(2, progress=False, checkpoint=tmp_path / "ckpt")
    learner.fit(5, progress=False, checkpoint=tmp_path / "later")
    shutil.copyfile(tmp_path / "later" / "state.pt", tmp_path / "ckpt" / "state.pt")  # weights replaced only
    with pytest.raises(
        CheckpointError, match=r"ckpt'? is inconsistent: state\.pt holds epoch 5 but meta\.json epoch 2"
    ):
        CHIRL.resume(tmp_path / "ckpt", probs, demos)
    # the intact checkpoint still resumes, at its own epoch
    assert CHIRL.resume(tmp_path / "later", probs, demos).epoch == 5


def test_checkpoint_consistency_checks(goalnav, tmp_path):
    _, probs, demos = goalnav
    for seed, d in ((1, "a"), (2, "b")):
        CHIRL(probs, demos, seed=seed, eval_every=0).fit(2, progress=False, checkpoint=tmp_path / d)
    a = tmp_path / "a"
    # same epoch, other weights: only the hash can tell
    shutil.copyfile(tmp_path / "b" / "state.pt", a / "state.pt")
    with pytest.raises(
        CheckpointError, match=r"'.*a' is inconsistent: state\.pt has SHA-256 .* meta\.json \(epoch 2\)"
    ):
        CHIRL.resume(a, probs, demos)
    # a truncated weights file
    data = (tmp_path / "b" / "state.pt").read_bytes()
    (a / "state.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="inconsistent"):
        CHIRL.resume(a, probs, demos)
    # metadata whose history disagrees with its epoch
    meta = json.loads((tmp_path / "b" / "meta.json").read_text())
    (a / "state.pt").write_bytes(data)
    (a / "meta.json").write_text(json.dumps({**meta, "history": meta["history"][:1]}))
    with pytest.raises(CheckpointError, match="at epoch 2 but holds a history of 1 epochs"):
        CHIRL.resume(a, probs, demos)
    (a / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"cannot read meta\.json"):
        CHIRL.resume(a, probs, demos)
    (a / "meta.json").unlink()
    with pytest.raises(CheckpointError, match=r"no meta\.json"):
        CHIRL.resume(a, probs, demos)
    (tmp_path / "b" / "state.pt").unlink()
    with pytest.raises(CheckpointError, match=r"'.*b': no state\.pt beside meta\.json"):
        CHIRL.resume(tmp_path / "b", probs, demos)
    assert issubclass(CheckpointError, CHIRLError) and issubclass(CheckpointError, ValueError)


def test_fit_rejects_bad_counts(goalnav):
    _, probs, demos = goalnav
    learner = CHIRL(probs, demos, seed=0, eval_every=0)
    with pytest.raises(ConfigError, match=r"epochs must be an int >= 0; got -1"):
        learner.fit(-1, progress=False)
    with pytest.raises(ValueError, match="checkpoint_every must be an int >= 0; got -5"):
        learner.fit(2, progress=False, checkpoint_every=-5)
    with pytest.raises(CHIRLTypeError, match=r"epochs must be an int >= 0; got 2.5 \(float\)"):
        learner.fit(2.5, progress=False)
    with pytest.raises(TypeError, match="epochs must be an int"):
        learner.fit(True, progress=False)
    assert learner.epoch == 0 and not learner.history
    with pytest.raises(ConfigError, match="eval_every must be an int >= 0; got -1"):
        CHIRL(probs, demos, eval_every=-1)
    assert learner.fit(np.int64(1), progress=False).epochs == 1


class LinearContextReward(RewardModel):
    """MaxEnt-style linear reward on features + context one-hot: the same learner code path."""

    def __init__(self, hierarchy, d):
        super().__init__()
        self.hierarchy = hierarchy
        self.w = torch.nn.Parameter(torch.zeros(d + hierarchy.n_contexts, dtype=torch.float64))

    def forward(self, features, contexts):
        ctxs = [contexts] if isinstance(contexts, Context) else list(contexts)
        x = features if features.dim() == 3 else features.unsqueeze(0).expand(len(ctxs), -1, -1)
        onehot = torch.zeros(len(ctxs), x.shape[1], self.hierarchy.n_contexts, dtype=x.dtype)
        for b, c in enumerate(ctxs):
            onehot[b, :, self.hierarchy.index(c)] = 1.0
        return torch.cat([x, onehot], dim=2) @ self.w


def test_custom_reward_model_on_the_same_path(goalnav):
    h, probs, demos = goalnav
    model = LinearContextReward(h, 25)
    learner = CHIRL(probs, demos, model, l1=0.0, l2=0.0, lr=0.1, eval_every=0)
    assert learner.model_dtype == torch.float64
    res = learner.fit(30, progress=False)
    assert res.history[-1].nll < res.history[0].nll
    # the gradient the learner applied is exactly sum_kappa phi^T (mu_R - mu_D) (no regulariser)
    learner.model.zero_grad()
    g = np.zeros(25 + h.n_contexts)
    rs = learner.rewards()
    from chirl._maxent import maxent_step

    for c in learner.trained_contexts:
        step = maxent_step(learner.problems[c].model, rs[c], learner.stats[c], tol=1e-10)
        g[:25] += learner.problems[c].features.T @ step.gradient
        g[25 + h.index(c)] += step.gradient.sum()
    w0 = learner.model.w.detach().clone()
    learner.config["lr"] = 0.0
    for grp in learner.optimizer.param_groups:
        grp["lr"] = 0.0
    learner.step()
    np.testing.assert_allclose(learner.model.w.grad.numpy(), g, rtol=1e-6, atol=1e-6)
    assert torch.equal(learner.model.w.detach(), w0)


def test_repeated_feature_rows_are_evaluated_once(goalnav):
    """A leaf whose states share feature rows: the model sees each distinct row once, and the
    rewards and the gradient the learner applies are those of the full feature matrix."""
    h, probs, demos = goalnav
    coarse = np.repeat(np.eye(5), 5, axis=0)  # (25, 5): each cell's grid row, 5 distinct rows
    probs = [dataclasses.replace(p, features=coarse) for p in probs]
    seen: list[int] = []

    class Spy(LinearContextReward):
        def forward(self, features, contexts):
            seen.append(features.shape[-2])
            return super().forward(features, contexts)

    learner = CHIRL(probs, demos, Spy(h, 5), l1=0.0, l2=0.0, lr=0.1, eval_every=0)
    learner.fit(3, progress=False)
    assert set(seen) == {5}
    ctxs = list(learner.trained_contexts)
    with torch.no_grad():
        full = LinearContextReward.forward(learner.model, torch.as_tensor(coarse), ctxs)
    rs = learner.rewards(ctxs)
    for b, c in enumerate(ctxs):
        np.testing.assert_allclose(rs[c], full[b].numpy(), rtol=0, atol=1e-12)
    from chirl._maxent import maxent_step

    g = np.zeros(5 + h.n_contexts)
    for c in ctxs:
        step = maxent_step(learner.problems[c].model, rs[c], learner.stats[c], tol=1e-10)
        g[:5] += coarse.T @ step.gradient
        g[5 + h.index(c)] += step.gradient.sum()
    for grp in learner.optimizer.param_groups:
        grp["lr"] = 0.0
    learner.step()
    np.testing.assert_allclose(learner.model.w.grad.numpy(), g, rtol=1e-6, atol=1e-6)
    # a model that is not row-wise gets every state's row
    seen.clear()
    Spy.rowwise = False
    CHIRL(probs, demos, Spy(h, 5), l1=0.0, l2=0.0, eval_every=0).fit(1, progress=False)
    assert set(seen) == {25}


def test_learner_rejects_bad_configuration(goalnav):
    _, probs, demos = goalnav
    with pytest.raises(ValueError, match="lr must be"):
        CHIRL(probs, demos, lr=-1.0)
    with pytest.raises(ValueError, match="scale must be"):
        CHIRL(probs, demos, scale="max")
    with pytest.raises(ValueError, match="contexts_per_epoch must be"):
        CHIRL(probs, demos, contexts_per_epoch=0)
    with pytest.raises(TypeError, match="demonstrations must be"):
        CHIRL(probs, [1, 2])


def test_warm_start_passes_previous_values(goalnav, monkeypatch, tmp_path):
    import hmdp.solvers

    _, probs, demos = goalnav
    real = hmdp.solvers.soft_value_iteration
    seen = []

    def soft_with_values0(model, *, values0=None, **kw):
        seen.append(None if values0 is None else np.array(values0))
        return real(model, **kw)

    monkeypatch.setattr(hmdp.solvers, "soft_value_iteration", soft_with_values0)
    learner = CHIRL(probs, demos, seed=0, eval_every=0)
    learner.fit(2, progress=False)
    n = len(learner.trained_contexts)
    assert all(v is None for v in seen[:n]) and all(v is not None for v in seen[n:])
    last = {c: learner.last_steps[c].values for c in learner.trained_contexts}
    learner.save(tmp_path / "c")
    seen.clear()
    resumed = CHIRL.resume(tmp_path / "c", probs, demos)
    resumed.fit(3, progress=False)
    for c, v in zip(resumed.trained_contexts, seen[:n], strict=True):
        np.testing.assert_allclose(v, last[c])


@settings(max_examples=60, deadline=None)
@given(
    exps=st.lists(st.floats(-90.0, 2.0), min_size=1, max_size=40),
    signs=st.lists(st.booleans(), min_size=40, max_size=40),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_negligible_gradient_entries_are_dropped_only_below_rounding(exps, signs, dtype):
    """Entries below max(eps^2 max|g|, tiny) are zeroed, the rest kept bit for bit; cast to the
    model's dtype, nothing subnormal is left (x86 handles subnormals in microcode)."""
    from chirl._learner import _drop_negligible

    # signs has 40 entries, exps at most 40: zip pairs each exponent with a sign
    g = np.array([(-1.0 if s else 1.0) * 10.0**e for e, s in zip(exps, signs, strict=False)])
    g = g.reshape(1, -1)
    orig = g.copy()
    out = _drop_negligible(g, dtype)
    assert out is g
    eps = torch.finfo(dtype).eps
    cut = max(np.abs(orig).max() * eps * eps, torch.finfo(dtype).tiny)
    keep = np.abs(orig) >= cut
    np.testing.assert_array_equal(out[keep], orig[keep])
    assert not out[~keep].any()
    assert np.abs(orig[~keep]).sum() <= orig.size * cut
    if np.abs(orig).max() > 1e-20:
        assert np.abs(orig[~keep]).max(initial=0.0) < eps * eps * np.abs(orig).max()
    cast = torch.as_tensor(out, dtype=dtype).abs()
    assert not ((cast > 0) & (cast < torch.finfo(dtype).tiny)).any()


def test_dropping_negligible_entries_keeps_the_float32_gradient(goalnav, monkeypatch):
    """The learner's float32 parameter gradient with occupancy differences spanning 1e-70 to 1
    agrees with the float64 one of the undropped differences to float32 rounding."""
    import chirl._learner as learner_module
    from chirl._maxent import maxent_step as real_step

    _, probs, demos = goalnav
    rng = np.random.default_rng(3)

    def tiny_tails(*args, **kwargs):
        res = real_step(*args, **kwargs)
        g = res.gradient.copy()
        g[::2] = rng.choice([-1.0, 1.0], g[::2].size) * 10.0 ** rng.uniform(-70, -30, g[::2].size)
        return dataclasses.replace(res, gradient=g)

    monkeypatch.setattr(learner_module, "maxent_step", tiny_tails)
    learner = CHIRL(probs, demos, l1=0.0, l2=0.0, eval_every=0, seed=0)
    assert learner.model_dtype == torch.float32
    applied: dict[str, np.ndarray] = {}
    for grp in learner.optimizer.param_groups:
        grp["lr"] = 0.0
    learner.step()
    for name, p in learner.model.named_parameters():
        applied[name] = p.grad.detach().numpy().astype(np.float64)
    # the reference: the same network in float64, the same (undropped) differences
    ref = learner.model.to(torch.float64)
    ref.zero_grad()
    ctxs = learner._epoch_contexts()
    total = torch.zeros((), dtype=torch.float64)
    for c, res in learner.last_steps.items():
        if c not in ctxs:
            continue
        r = ref(torch.as_tensor(learner.problems[c].features, dtype=torch.float64), [c])[0]
        total = total + (r * torch.as_tensor(res.gradient)).sum()
    total.backward()
    for name, p in ref.named_parameters():
        want = p.grad.numpy()
        scale = np.abs(want).max() + 1e-30
        np.testing.assert_allclose(applied[name], want, rtol=0, atol=1e-5 * scale, err_msg=name)
