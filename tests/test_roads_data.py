"""chirl.roads data: generation from highway-env, the on-disk layout, validation, import."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from chirl._errors import RoadsDataError
from chirl.roads import _render
from chirl.roads._dataset import EGO_CELL, RoadsDataset, import_recordings
from chirl.roads._scenes import generate, trajectory_to_path

N = 8  # one scene per (rule, manoeuvre) context
OFFROAD = np.array(_render.OFFROAD, dtype=np.uint8)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> RoadsDataset:
    return generate(tmp_path_factory.mktemp("roads") / "ds", N, 0, progress=False)


@pytest.fixture
def copy(data: RoadsDataset, tmp_path: Path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(data.directory, out, ignore=shutil.ignore_patterns("cache"))
    return out


def brute_force_path_ok(path: np.ndarray) -> bool:
    cells = [tuple(int(v) for v in c) for c in path]
    if len(cells) < 2 or cells[0] != EGO_CELL:
        return False
    for a, b in itertools.pairwise(cells):
        if max(abs(a[0] - b[0]), abs(a[1] - b[1])) != 1:
            return False
    inside = [0 <= r < 64 and 0 <= c < 64 for r, c in cells]
    r, c = cells[-1]
    return all(inside[:-1]) and not inside[-1] and -1 <= r <= 64 and -1 <= c <= 64


def test_layout_and_labels(data: RoadsDataset) -> None:
    d = data.directory
    meta = json.loads((d / "meta.json").read_text())
    assert meta["format"] == "chirl-roads" and meta["version"] == 1 and meta["scenes"] == N
    assert meta["image_size"] == 256 and meta["grid"] == 64 and meta["metres_per_cell"] == 1.0
    header = (d / "scenes.csv").read_text().splitlines()[0]
    assert header == "scene,image,rule,manoeuvre,junction,split,length"
    assert sorted(p.name for p in (d / "images").iterdir()) == [f"{i:06d}.png" for i in range(N)]
    z = np.load(d / "paths.npz")
    assert z["offsets"].dtype == np.int64 and z["cells"].dtype == np.int16 and z["offsets"][0] == 0
    # balanced: every context exactly once
    assert sorted(data.context(i) for i in range(N)) == sorted(c.label for c in data.hierarchy.contexts)
    assert set(data.indices(junction=False).tolist()) == {
        i for i in range(N) if data.scenes[i].manoeuvre == "LF"
    }
    assert len(data.indices("test")) + len(data.indices("train")) == N


def test_paths_follow_the_convention_and_the_manoeuvre(data: RoadsDataset) -> None:
    for i, s in enumerate(data.scenes):
        p = data.path(i)
        assert brute_force_path_ok(p), (i, p)
        assert len({tuple(c) for c in p.tolist()}) == len(p)  # no cell twice
        r, c = p[-1]
        # the exit border fits the manoeuvre under both rules (LHT: mirrored and TL <-> TR)
        if s.manoeuvre in ("LF", "ST"):
            assert r == -1 and abs(c - 32) <= 4, (s, p[-1])
        elif s.manoeuvre == "TL":
            assert c == -1 and r < 52, (s, p[-1])
        else:
            assert c == 64 and r < 52, (s, p[-1])
        if s.manoeuvre == "LF":
            assert (p[:, 1] == 32).all()  # straight up the lane, on the centre line in both rules


def test_images_not_blank_and_road_under_every_path(data: RoadsDataset) -> None:
    images = data.images(range(N))
    assert images.shape == (N, 256, 256, 3) and images.dtype == np.uint8
    for i in range(N):
        img = images[i]
        # independent reference: the PNG decoded by PIL
        png = np.asarray(Image.open(data.directory / data.scenes[i].image).convert("RGB"))
        np.testing.assert_array_equal(img, png)
        offroad = (img == OFFROAD).all(axis=2)
        road = (img == np.array(_render.ROAD, dtype=np.uint8)).all(axis=2)
        assert 0.2 < offroad.mean() < 0.95 and road.mean() > 0.05, i
        ego = img[200:216, 120:136].reshape(-1, 3)
        assert (ego == np.array((50, 200, 0))).all(axis=1).any(), i  # the ego, green, at its pixel
        # every in-grid path cell sits on road (road, markings or vehicles), not off-road
        blocks = [offroad[4 * r : 4 * r + 4, 4 * c : 4 * c + 4].any() for r, c in data.path(i)[:-1]]
        assert np.mean(blocks) < 0.05, (i, data.context(i), np.mean(blocks))


def test_lht_scenes_are_mirrors_of_rht_geometry(data: RoadsDataset) -> None:
    # Behind the ego the road is two-way: the ego lane's outer edge is a continuous line and the
    # centre line (towards oncoming traffic) is striped. RHT: the centre line is 2 m (8 px) left
    # of the ego (col 120); LHT, mirrored, 8 px right (col 255 - 120 = 135).
    images = data.images(range(N))
    for i, s in enumerate(data.scenes):
        band = images[i][216:256]
        white = (band == 255).all(axis=2).mean(axis=0)
        striped = np.flatnonzero((white > 0.1) & (white < 0.9))
        striped = striped[(striped > 96) & (striped < 160)]
        expected = 120 if s.rule == "RHT" else 135
        assert len(striped) and np.abs(striped - expected).max() <= 1, (i, s.rule, striped)
        assert data.path(i)[1, 1] == 32  # the ego starts up its lane in both rules


def test_mirror_transform_of_a_trajectory() -> None:
    # a right turn trajectory in pixels, mirrored: cells map col -> 63 - col off the centre line
    t = np.linspace(0, 1, 200)
    pix = np.stack([208 - 150.37 * t, 128 + 201.3 * t**2], axis=1)  # from the ego point
    rht = trajectory_to_path(pix)
    mir = pix.copy()
    mir[:, 1] = 256 - mir[:, 1]
    lht = trajectory_to_path(mir)
    assert brute_force_path_ok(rht) and brute_force_path_ok(lht)
    np.testing.assert_array_equal(lht[1:, 0], rht[1:, 0])
    np.testing.assert_array_equal(lht[1:, 1], 63 - rht[1:, 1])
    assert rht[-1, 1] == 64 and lht[-1, 1] == -1
    assert tuple(rht[0]) == tuple(lht[0]) == EGO_CELL and len(rht) == len(lht)


def test_geometry_helpers() -> None:
    # heading east -> one counter-clockwise turn; a point 10 m ahead lands 40 px above the ego
    assert _render.quarter_turns(0.0) == 1 and _render.quarter_turns(-np.pi / 2) == 0
    assert _render.quarter_turns(np.pi) == 3 and _render.quarter_turns(np.pi / 2) == 2
    origin = np.array([3.0, -7.0])
    for heading, ahead in [(0.0, (1, 0)), (np.pi / 2, (0, 1)), (np.pi, (-1, 0)), (-np.pi / 2, (0, -1))]:
        k = _render.quarter_turns(heading)
        pts = origin + np.array([[0, 0], [10 * ahead[0], 10 * ahead[1]]], dtype=float)
        px = _render.ego_frame_pixels(pts, origin, k)
        np.testing.assert_allclose(px, [[208, 128], [168, 128]], atol=1e-9)
    assert _render.pixel_to_cell(np.array([[208.0, 128.0 - 1e-9]])).tolist() == [[52, 32]]


def test_closest_lane_matches_highway_env() -> None:
    from highway_env.road.road import RoadNetwork

    from chirl.roads._scenes import _make_env

    env = _make_env()
    env.reset(seed=1)
    net = env.road.network
    rng = np.random.default_rng(0)
    for _ in range(500):
        p, h = rng.uniform(-60, 60, 2), rng.uniform(-4, 4)
        assert net.get_closest_lane_index(p, h) == RoadNetwork.get_closest_lane_index(net, p, h)
        assert net.get_closest_lane_index(p) == RoadNetwork.get_closest_lane_index(net, p)
    env.close()


def test_same_seed_same_files(tmp_path: Path) -> None:
    a = generate(tmp_path / "a", 2, 7, progress=False)
    b = generate(tmp_path / "b", 2, 7, progress=False)
    for name in ("scenes.csv", "images/000000.png", "images/000001.png"):
        assert (a.directory / name).read_bytes() == (b.directory / name).read_bytes()
    for i in range(2):
        np.testing.assert_array_equal(a.path(i), b.path(i))
    # regenerating into an existing data set directory replaces it
    c = generate(tmp_path / "a", 2, 8, progress=False)
    assert c.meta["seed"] == 8


def test_cache_is_rebuilt_when_an_image_changes(copy: Path) -> None:
    ds = RoadsDataset.load(copy)
    first = ds.images([0, 3])
    new = np.zeros((256, 256, 3), dtype=np.uint8)
    new[::2] = 7
    Image.fromarray(new).save(copy / "images/000003.png")
    again = RoadsDataset.load(copy).images([0, 3])
    np.testing.assert_array_equal(again[0], first[0])
    np.testing.assert_array_equal(again[1], new)
    assert len(list((copy / "cache").glob("images-*.npy"))) == 1


def test_corrupt_png_is_named(copy: Path) -> None:
    (copy / "images/000002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    ds = RoadsDataset.load(copy)
    with pytest.raises(RoadsDataError, match=r"000002\.png"):
        ds.images([0])


def test_truncated_paths_npz_is_named(copy: Path) -> None:
    raw = (copy / "paths.npz").read_bytes()
    (copy / "paths.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(RoadsDataError, match=r"paths\.npz"):
        RoadsDataset.load(copy)


def test_bad_meta_is_named(copy: Path) -> None:
    meta = json.loads((copy / "meta.json").read_text())
    meta["version"] = 2
    (copy / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RoadsDataError, match=r"meta\.json.*version"):
        RoadsDataset.load(copy)
    (copy / "meta.json").write_text("{not json")
    with pytest.raises(RoadsDataError, match=r"meta\.json"):
        RoadsDataset.load(copy)


def test_bad_path_step_is_named(copy: Path) -> None:
    z = dict(np.load(copy / "paths.npz"))
    cells = z["cells"].copy()
    o = z["offsets"]
    cells[o[3] + 2] += np.array([0, 3], dtype=np.int16)  # jump three columns
    np.savez(copy / "paths.npz", offsets=o, cells=cells)
    with pytest.raises(RoadsDataError, match=r"paths\.npz: scene 3: path step 1: .* not 8-neighbours"):
        RoadsDataset.load(copy)


def test_bad_scene_row_is_named(copy: Path) -> None:
    lines = (copy / "scenes.csv").read_text().splitlines()
    parts = lines[2].split(",")
    parts[3] = "UTURN"
    lines[2] = ",".join(parts)
    (copy / "scenes.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(RoadsDataError, match=r"scenes\.csv: row 3 \(scene 1\): manoeuvre"):
        RoadsDataset.load(copy)


def test_import_recordings_of_another_size(data: RoadsDataset, copy: Path, tmp_path: Path) -> None:
    # a "CARLA" recording at 512 px and 0.5 m per cell: each image upsampled 2x (exact blocks)
    for s in data.scenes:
        img = np.asarray(Image.open(copy / s.image).convert("RGB"))
        Image.fromarray(img.repeat(2, axis=0).repeat(2, axis=1)).save(copy / s.image)
    meta = json.loads((copy / "meta.json").read_text())
    meta.update(image_size=512, metres_per_cell=0.5, source="CARLA Town03")
    (copy / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RoadsDataError, match="image_size must be 256"):
        RoadsDataset.load(copy)
    out = import_recordings(copy, tmp_path / "imported")
    assert out.n_scenes == N and out.metres_per_cell == 0.5 and out.image_size == 256
    assert "CARLA Town03" in out.meta["source"]
    originals, imported = data.images(range(N)), out.images(range(N))
    assert np.abs(originals.astype(int) - imported.astype(int)).mean() < 2.0
    for i in range(N):
        np.testing.assert_array_equal(out.path(i), data.path(i))
        assert out.scenes[i] == data.scenes[i]
    # a PNG of the wrong size in the source is named
    Image.fromarray(np.zeros((100, 100, 3), dtype=np.uint8)).save(copy / data.scenes[5].image)
    with pytest.raises(RoadsDataError, match=r"000005\.png is 100 x 100"):
        import_recordings(copy, tmp_path / "imported2")
