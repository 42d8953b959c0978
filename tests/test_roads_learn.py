"""chirl.roads reward networks, training, scoring, the bench cell, the table and the CLI (part C).

The data set here is a small in-memory stand-in with RoadsDataset's interface (32 x 32 images,
8 x 8 grids), so training runs take a second; the nets are the same code at any image size.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from chirl import ModularReward
from chirl.bench import Cell, CellOutcome, CellResult, ResultStore
from chirl.metrics import mhd
from chirl.roads import _learn
from chirl.roads._bench import cell_name, cost_figure, load_results, plan_roads, roads_table, run_roads_sweep
from chirl.roads._learn import (
    evaluate,
    fit,
    load_model,
    sample_seed,
    save_model,
    score_scenes,
)
from chirl.roads._nets import (
    ConstantReward,
    ContextChannelReward,
    DownsampleBlock,
    ImageModuleFactory,
    NonBottleneck1d,
    UpsampleBlock,
    build_reward,
    chirl_reward,
    hirl_reward,
    roads_hierarchy,
)

MOVES = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]  # the spec's order


# ---- a small data set with RoadsDataset's interface --------------------------------------------------
@dataclass(frozen=True)
class FakeScene:
    index: int
    image: str
    rule: str
    manoeuvre: str
    junction: bool
    split: str


def _path(grid: int, manoeuvre: str, rule: str) -> np.ndarray:
    r, c = grid - 3, grid // 2
    cells = [(r, c)]
    turn = {"LF": 0, "ST": 0, "TL": -1, "TR": 1}[manoeuvre] * (-1 if rule == "LHT" else 1)
    while 0 <= r < grid and 0 <= c < grid:
        if turn and r < grid // 2:
            c += turn
        else:
            r -= 1
        cells.append((r, c))
    return np.array(cells, dtype=np.int64)


class FakeDataset:
    """``n`` scenes cycling through the 8 contexts; every third block of 8 is the test split."""

    def __init__(self, n: int = 24, image_size: int = 32, seed: int = 0) -> None:
        self.image_size = image_size
        self.grid = image_size // 4
        self.metres_per_cell = 1.0
        self.directory = "<fake>"
        self.hierarchy = roads_hierarchy()
        rules, mans = ("RHT", "LHT"), ("LF", "TL", "TR", "ST")
        self.scenes = tuple(
            FakeScene(
                i,
                f"images/{i:06d}.png",
                rules[(i // 4) % 2],
                mans[i % 4],
                mans[i % 4] != "LF",
                "test" if (i // 8) % 3 == 2 else "train",
            )
            for i in range(n)
        )
        self.n_scenes = n
        self._paths = [_path(self.grid, s.manoeuvre, s.rule) for s in self.scenes]
        rng = np.random.default_rng(seed)
        imgs = rng.integers(0, 60, size=(n, image_size, image_size, 3), dtype=np.uint8)
        for i, p in enumerate(self._paths):  # a bright road under each path
            for r, c in p[:-1]:
                imgs[i, 4 * r : 4 * r + 4, 4 * c : 4 * c + 4] = 200
        self._images = imgs

    def path(self, i):
        return self._paths[int(i)].copy()

    def paths(self, indices):
        return [self.path(i) for i in indices]

    def images(self, indices):
        return self._images[np.asarray(indices, dtype=np.int64)]

    def indices(self, split=None, junction=None):
        return np.array(
            [
                s.index
                for s in self.scenes
                if (split is None or s.split == split) and (junction is None or s.junction == junction)
            ],
            dtype=np.int64,
        )

    def context(self, i):
        s = self.scenes[int(i)]
        return f"rule({s.rule})/manoeuvre({s.manoeuvre})"


@pytest.fixture(scope="module")
def ds():
    return FakeDataset()


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: these convolutions are tiny, and the machine is shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


SMALL = (12, 16, 24)  # channel widths of the training tests (the blocks are the same at any width)


@pytest.fixture
def fake_load(monkeypatch, ds):
    """Any data directory loads as the fake data set (the CLI and the bench cell take paths)."""
    monkeypatch.setattr(_learn, "_load", lambda d: ds if isinstance(d, (str, Path)) else d)
    return ds


# ---- dense references -------------------------------------------------------------------------------
def ref_log_policy(r: np.ndarray, gamma: float) -> np.ndarray:
    """Soft VI by dense numpy sweeps to 1e-13: log pi (8, G, G); moves off the grid reach V = 0."""
    g = r.shape[0]
    v = np.zeros((g, g))
    for _ in range(5000):
        vp = np.zeros((g + 2, g + 2))
        vp[1:-1, 1:-1] = v
        q = np.stack([r + gamma * vp[1 + dr : 1 + dr + g, 1 + dc : 1 + dc + g] for dr, dc in MOVES])
        m = q.max(0)
        vn = m + np.log(np.exp(q - m).sum(0))
        done = np.abs(vn - v).max() < 1e-13
        v = vn
        if done:
            break
    return q - v


def ref_nll(log_pi: np.ndarray, path: np.ndarray) -> float:
    total = 0.0
    for (r0, c0), (r1, c1) in itertools.pairwise(path):
        total -= log_pi[MOVES.index((int(r1 - r0), int(c1 - c0))), r0, c0]
    return total


def brute_mhd(a: np.ndarray, b: np.ndarray) -> float:
    d = np.sqrt(((a[:, None, :].astype(float) - b[None, :, :]) ** 2).sum(-1))
    return max(d.min(1).mean(), d.min(0).mean())


def _pen(module: torch.nn.Module, l1: float, l2: float) -> float:
    return sum(l1 * p.abs().sum().item() + 0.5 * l2 * (p * p).sum().item() for p in module.parameters())


# ---- blocks -----------------------------------------------------------------------------------------
def test_downsample_block_shapes_and_pooled_channels():
    torch.manual_seed(0)
    x = torch.rand(2, 3, 256, 256)
    d1 = DownsampleBlock(3, 16).eval()
    y = d1(x)
    assert y.shape == (2, 16, 128, 128)
    # eval-mode BN at its initial statistics divides by sqrt(1 + eps); the last 3 channels are the pool
    pooled = torch.nn.functional.max_pool2d(x, 2) / math.sqrt(1 + 1e-3)
    torch.testing.assert_close(y[:, 13:], torch.relu(pooled))
    assert DownsampleBlock(16, 32)(y).shape == (2, 32, 64, 64)


def test_nonbottleneck_keeps_shape_and_is_identity_with_zero_weights():
    x = torch.rand(2, 32, 64, 64)
    for dilation in (1, 2):
        block = NonBottleneck1d(32, dilation=dilation)
        assert block(x).shape == x.shape
        for p in block.parameters():
            torch.nn.init.zeros_(p)
        block.eval()
        torch.testing.assert_close(block(x), x)  # residual: relu(0 + x) = x for x >= 0


def test_upsample_block_doubles():
    assert UpsampleBlock(64, 32)(torch.rand(2, 64, 32, 32)).shape == (2, 32, 64, 64)


# ---- models -----------------------------------------------------------------------------------------
def _images(b: int, s: int = 32) -> torch.Tensor:
    return torch.rand(b, 3, s, s, generator=torch.Generator().manual_seed(1))


def test_chirl_model_is_the_composition_along_each_context():
    h = roads_hierarchy()
    model = chirl_reward(h, image_size=32, seed=0).eval()
    x = _images(1).expand(8, -1, -1, -1)  # one image under all eight contexts
    with torch.no_grad():
        out = model(x, list(h.contexts))
    assert out.shape == (8, 8, 8)
    flat = out.reshape(8, -1)
    for i in range(8):
        for j in range(i):
            assert not torch.allclose(flat[i], flat[j]), (h.contexts[i].label, h.contexts[j].label)
    blocks = model.net.blocks
    with torch.no_grad():
        for k, ctx in enumerate(h.contexts):
            u = h.value_index("rule", ctx.values[0])
            v = h.value_index("manoeuvre", ctx.values[1])
            ref = blocks["root"].sets[0](x[:1])
            ref = blocks["manoeuvre"].sets[v](blocks["rule"].sets[u](ref))
            ref = blocks["leaf:manoeuvre"].sets[0](ref)
            torch.testing.assert_close(out[k], ref[0, 0], rtol=1e-5, atol=1e-6)


def test_factory_through_modular_reward_256_gives_64_maps():
    h = roads_hierarchy()
    net = ModularReward(h, 3 * 256 * 256, factory=ImageModuleFactory(), device="cpu", seed=0).eval()
    rows = torch.rand(2, 1, 3 * 256 * 256)
    with torch.no_grad():
        out = net.forward_groups([(rows, [h.contexts[0], h.contexts[5]])])[0]
    assert out.shape == (2, 1, 64 * 64)


def test_hirl_networks_are_independent():
    h = roads_hierarchy()
    model = hirl_reward(h, image_size=32, seed=0)
    model.eval()
    x = _images(2)
    out = model(x, [h.contexts[2], h.contexts[6]])
    out[0].sum().backward()
    nets = model.net.blocks["context"].sets
    for k, net in enumerate(nets):
        touched = any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
        assert touched == (k == 2)
    with torch.no_grad():
        torch.testing.assert_close(out[1], nets[6](x[1:]).reshape(8, 8))


def test_deepirl_is_one_network_on_context_channels():
    h = roads_hierarchy()
    model = ContextChannelReward(h, image_size=32, seed=0).eval()
    x = _images(1)
    with torch.no_grad():
        out = model(x, [h.contexts[3]])
        onehot = torch.zeros(1, 8, 32, 32)
        onehot[:, 3] = 1.0
        torch.testing.assert_close(out[0], model.net(torch.cat([x, onehot], 1))[0, 0])


def test_penalties_weight_by_counts():
    h = roads_hierarchy()
    l1, l2 = 1e-3, 0.8
    ctxs = [h.contexts[i] for i in (0, 0, 1, 5, 7)]
    chirl = chirl_reward(h, image_size=32, seed=0)
    b = chirl.net.blocks
    expect = 0.0
    for c in ctxs:
        u, v = h.value_index("rule", c.values[0]), h.value_index("manoeuvre", c.values[1])
        expect += _pen(b["root"], l1, l2) + _pen(b["rule"].sets[u], l1, l2)
        expect += _pen(b["manoeuvre"].sets[v], l1, l2) + _pen(b["leaf:manoeuvre"], l1, l2)
    assert chirl.penalty(ctxs, l1, l2).item() == pytest.approx(expect, rel=1e-5)
    hirl = hirl_reward(h, image_size=32, seed=0)
    nets = hirl.net.blocks["context"].sets
    expect = sum(_pen(nets[h.index(c)], l1, l2) for c in ctxs)
    assert hirl.penalty(ctxs, l1, l2).item() == pytest.approx(expect, rel=1e-5)
    deep = ContextChannelReward(h, image_size=32, seed=0)
    assert deep.penalty(ctxs, l1, l2).item() == pytest.approx(5 * _pen(deep, l1, l2), rel=1e-5)
    assert ConstantReward(h, image_size=32).penalty(ctxs, l1, l2).item() == 0.0


def test_seeded_init_ignores_global_rng():
    a = build_reward("deepirl", image_size=32, seed=3)
    torch.manual_seed(123)
    b = build_reward("deepirl", image_size=32, seed=3)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)


# ---- training and scoring ---------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["chirl", "hirl", "deepirl"])
def test_training_lowers_the_training_nll(ds, method):
    kw = {"epochs": 3, "seed": 0, "lr": 2e-2, "batch_size": 8, "widths": SMALL, "progress": False}
    f = fit(ds, method, **kw)
    assert len(f.train_nll) == 3 and f.n_train == 16
    assert f.train_nll[-1] < f.train_nll[0]
    train = ds.indices("train")
    init = build_reward(method, ds.hierarchy, image_size=32, widths=SMALL, seed=0)
    before = evaluate(init, ds, indices=train, samples=1)["nll_full"]
    after = evaluate(f.model, ds, indices=train, samples=1)["nll_full"]
    assert after < before


def test_training_is_reproducible(ds):
    kw = {"epochs": 1, "seed": 4, "batch_size": 8, "widths": SMALL, "progress": False}
    a, b = fit(ds, "chirl", **kw), fit(ds, "chirl", **kw)
    assert a.train_nll == b.train_nll
    for (k, v), (_, w) in zip(a.model.state_dict().items(), b.model.state_dict().items(), strict=True):
        assert torch.equal(v, w), k
    c = fit(ds, "chirl", **{**kw, "seed": 5})
    assert c.train_nll != a.train_nll


def test_constant_and_random_rows_match_dense_references(ds):
    test = ds.indices("test")
    gamma = 0.95
    log_pi = ref_log_policy(np.zeros((ds.grid, ds.grid)), gamma)
    nll = np.array([ref_nll(log_pi, ds.path(i)) for i in test])
    junction = np.array([ds.scenes[i].junction for i in test])
    got = evaluate(ConstantReward(ds.hierarchy, image_size=32), ds, "test", gamma=gamma, samples=2)
    assert got["nll_full"] == pytest.approx(nll.mean(), abs=1e-5)  # VI tol 1e-8: V within 2e-7
    assert got["nll_junction"] == pytest.approx(nll[junction].mean(), abs=1e-5)
    assert got["n_full"] == 8 and got["n_junction"] == 6
    rnd = evaluate("random", ds, "test", samples=2)
    moves = np.array([len(ds.path(i)) - 1 for i in test])
    assert rnd["nll_full"] == pytest.approx(np.mean(moves) * math.log(8.0), rel=1e-12)


def test_mhd_is_the_metric_on_the_same_samples(ds):
    from chirl.roads._softvi import sample_paths, soft_value_iteration

    model = build_reward("deepirl", ds.hierarchy, image_size=32, seed=1).eval()
    idx = ds.indices("test")[:3]
    s = score_scenes(model, ds, idx, samples=4, seed=7, batch_size=2)
    with torch.no_grad():
        r = model(
            torch.from_numpy(ds.images(idx)).permute(0, 3, 1, 2).float() / 255,
            [ds.hierarchy.context(ds.context(i)) for i in idx],
        )
    lp = np.asarray(soft_value_iteration(r.double().numpy(), 0.95).log_policy)
    g = ds.grid

    def inside(p):
        return p[(p[:, 0] >= 0) & (p[:, 0] < g) & (p[:, 1] >= 0) & (p[:, 1] < g)]

    for k, i in enumerate(idx):
        demo = ds.path(i)
        drawn = sample_paths(lp[k : k + 1], demo[:1], 4, seed=sample_seed(7, int(i)))[0]
        direct = np.mean([mhd(inside(demo), inside(p)) for p in drawn])
        brute = np.mean([brute_mhd(inside(demo), inside(p)) for p in drawn])
        assert s.mhd[k] == pytest.approx(direct, rel=1e-12)
        assert s.mhd[k] == pytest.approx(brute, rel=1e-9)
        assert s.nll[k] == pytest.approx(ref_nll(lp[k], demo), rel=1e-9)


def test_state_dict_round_trip_weights_only(ds, tmp_path):
    f = fit(ds, "chirl", epochs=1, seed=0, batch_size=8, widths=SMALL, progress=False)
    p = save_model(f.model, tmp_path / "m.pt")
    payload = torch.load(p, weights_only=True)
    assert payload["config"]["method"] == "chirl"
    back = load_model(p)
    x = torch.from_numpy(ds.images([0, 9])).permute(0, 3, 1, 2).float() / 255
    ctxs = [ds.hierarchy.context(ds.context(i)) for i in (0, 9)]
    with torch.no_grad():
        torch.testing.assert_close(back(x, ctxs), f.model(x, ctxs), rtol=0, atol=0)
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(Exception, match=r"bad\.pt"):
        load_model(tmp_path / "bad.pt")


# ---- CLI, bench and table ---------------------------------------------------------------------------
def test_cli_train_json_keys(fake_load, capsys):
    from chirl.cli import main

    argv = ["roads", "train", "DATA", "--method", "chirl", "--epochs", "1", "--batch-size", "8", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    for k in (
        "nll_full",
        "mhd_full",
        "nll_junction",
        "mhd_junction",
        "seconds_per_epoch",
        "epochs",
        "peak_rss_mb",
    ):
        assert k in out, k
    assert out["epochs"] == 1 and out["peak_rss_mb"] > 0
    assert main(["roads", "train", "DATA", "--method", "constant", "--json"]) == 0
    text = capsys.readouterr().out

    def no_nan(name):
        raise AssertionError(f"not strict JSON: {name}")

    out = json.loads(text, parse_constant=no_nan)
    assert out["epochs"] == 0 and out["seconds_per_epoch"] is None
    assert main(["roads", "train", "DATA", "--method", "nope", "--json"]) == 2


def _outcome(method, repeat, nll, extra=None):
    cell = Cell(method, "roads", 16, repeat, 1, 0 if method == "constant" else 5, None, (("data", "/d"),))
    result = CellResult(evd=math.nan, seconds_per_epoch=1.0, epochs=cell.epochs, nll=nll)
    out = CellOutcome(cell, result, None, 2.0, {}, "h:1", "2024-01-01T00:00:00Z")
    return cell, out


def test_table_from_a_hand_made_results_dir(tmp_path):
    store = ResultStore(tmp_path)
    store.repair()
    scores = {
        ("chirl", 0): (10.0, 2.0, 12.0, 3.0),
        ("chirl", 1): (12.0, 4.0, 14.0, 5.0),
        ("constant", 0): (50.0, 9.0, 51.0, 9.5),
    }
    for (m, rep), (nf, mf, nj, mj) in scores.items():
        cell, out = _outcome(m, rep, nf)
        store.append(out)
        rec = {
            "nll_full": nf,
            "mhd_full": mf,
            "nll_junction": nj,
            "mhd_junction": mj,
            "peak_rss_mb": 100.0,
            "n_train": 16,
            "n_test": 8,
            "n_junction": 6,
            "model": None,
        }
        (tmp_path / "cells").mkdir(exist_ok=True)
        (tmp_path / "cells" / f"{cell_name(cell.key)}.json").write_text(json.dumps(rec))
    cell, out = _outcome("hirl", 0, 20.0)  # a row without its cell file: NLL from the CSV only
    store.append(out)
    rows = load_results(tmp_path)
    text = roads_table(rows)
    lines = text.splitlines()
    assert lines[0].startswith("scale: 16 training scenes, 8 test scenes (6 at junctions), 5 epochs")
    assert lines[1].split() == ["Scenario", "Method", "NLL", "MHD", "(m)"]
    assert lines[2].split() == ["Full", "routes", "CHIRL", "11.00", "(1.41)", "3.00", "(1.41)"]
    assert lines[3].split() == ["HIRL", "20.00", "-"]
    assert lines[4].split() == ["constant", "50.00", "9.00"]
    assert lines[5].split() == ["Intersections", "CHIRL", "13.00", "(1.41)", "4.00", "(1.41)"]
    md = roads_table(rows, markdown=True)
    assert "| Full routes | CHIRL | 11.00 (1.41) | 3.00 (1.41) |" in md
    assert "| Intersections | constant | 51.00 | 9.50 |" in md


def test_bench_sweep_resumes_and_table_and_figure_read_it(fake_load, tmp_path, capsys):
    from chirl.cli import main

    cells = plan_roads("DATA", ["chirl", "constant"], 1, 1, options={"batch_size": 8})
    assert [(c.method, c.epochs, c.trajectories) for c in cells] == [("chirl", 1, 16), ("constant", 0, 16)]
    sweep = tmp_path / "sweep"
    report = run_roads_sweep(cells, sweep, progress=False)
    assert report.completed == 2 and not report.failed
    assert run_roads_sweep(cells, sweep, progress=False).skipped == 2  # resumed: nothing to do
    rows = load_results(sweep)
    assert {r["method"] for r in rows} == {"chirl", "constant"}
    for r in rows:
        assert math.isfinite(r["mhd_full"]) and r["nll_full"] == r["nll"]
    chirl_row = next(r for r in rows if r["method"] == "chirl")
    assert chirl_row["model"] is not None and Path(chirl_row["model"]).exists()
    assert main(["roads", "table", str(sweep)]) == 0
    assert "Intersections" in capsys.readouterr().out
    png = cost_figure(sweep, fake_load, tmp_path / "fig.png")
    assert png.stat().st_size > 1000


@pytest.mark.slow
def test_cli_end_to_end_on_generated_scenes(tmp_path, capsys):
    """generate -> train --json -> bench -> table -> figure on 16 highway-env scenes (256 x 256)."""
    from chirl.cli import main

    data = tmp_path / "data"
    assert (
        main(
            [
                "roads",
                "generate",
                "--out",
                str(data),
                "--scenes",
                "16",
                "--seed",
                "3",
                "--test-fraction",
                "0.5",
                "--no-progress",
            ]
        )
        == 0
    )
    capsys.readouterr()
    argv = ["roads", "train", str(data), "--method", "chirl", "--epochs", "1", "--batch-size", "8", "--json"]
    assert main([*argv, "--samples", "2", "--out", str(tmp_path / "m")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["epochs"] == 1 and out["n_train"] + out["n_test"] == 16
    assert all(math.isfinite(out[k]) for k in ("nll_full", "mhd_full", "seconds_per_epoch"))
    assert load_model(out["model_path"]).grid == 64
    sweep = tmp_path / "sweep"
    bench = ["roads", "bench", str(data), "--methods", "chirl,constant", "--repeats", "1", "--epochs", "1"]
    assert main([*bench, "--out", str(sweep), "--batch-size", "8", "--samples", "2", "--no-progress"]) == 0
    assert main(["roads", "table", str(sweep)]) == 0
    table = capsys.readouterr().out
    assert "CHIRL" in table and "constant" in table
    assert main(["roads", "figure", str(sweep), "--data", str(data), "--out", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").stat().st_size > 10_000
