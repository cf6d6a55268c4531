"""Procedural scene generator: layout geometry, regimes, independently re-checked solvability, determinism.

Generating costs ~0.5 s a simple and ~2 s a complex scene, so one scene per layout and regime is made
once for the module; the layout samplers (no planning) are checked on many draws. The checked-in split
tests read data/scenes-v2 and are skipped when it is missing.
"""
from __future__ import annotations

import filecmp
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import service.dataset.generator as gen
from service.dataset.generator import (LAYOUTS, SPLITS, Layout, Regime, generate_scene, generate_split,
                                       scene_rng, scene_to_json)
from service.scene.models import Scene
from service.sim.world import World

DATA = Path(__file__).resolve().parents[1] / "data" / "scenes-v2"


@pytest.fixture(scope="module")
def batch():
    """One scene per layout and regime."""
    return [generate_scene(scene_rng(123, f"pytest-{reg.value}", i), reg, f"t-{reg.value}-{lay.value}", layout=lay)
            for reg in Regime for i, lay in enumerate(LAYOUTS)]


def _elevation_deg(v) -> float:
    return 90.0 - math.degrees(math.acos(min(1.0, abs(float(v[2])) / float(np.linalg.norm(v)))))


def _tilt_deg(v) -> float:
    return math.degrees(math.acos(float(np.dot(v, [0.0, 0.0, -1.0]))))


def _draws(layout: Layout, n: int = 60):
    for i in range(n):
        rng = scene_rng(7, f"pytest-draw-{layout.value}", i)
        task = gen._sample_task(rng, layout)
        yield task, gen.LAYOUT_BUILDERS[layout](rng, task)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_layout_geometry_ranges(layout):
    tilts, leans, elevations = [], [], []
    for task, draw in _draws(layout):
        k = task.k
        rho = math.hypot(k[0], k[1])
        assert gen.K_RHO[0] <= rho <= gen.K_RHO[1] and gen.K_Z[0] <= k[2] <= gen.K_Z[1]
        assert abs(math.atan2(k[1], k[0])) <= gen.K_AZIMUTH + 1e-9
        tilts.append(_tilt_deg(task.v_b1))
        lean = np.array([task.v_b1[0], task.v_b1[1], 0.0])
        leans.append(math.degrees(math.acos(float(np.dot(lean / np.linalg.norm(lean), task.to_robot)))))
        main = draw.main
        v_b2 = np.subtract(main["b"], main["a"])
        elevations.append(_elevation_deg(v_b2))
        assert gen._point_distance(main, k) >= gen.MAIN_BRANCH_CLEAR - 1e-9
        # The peduncle's upper end lies on its parent: b2, or the tomato's truss rachis.
        parent = draw.parent[0] if draw.parent else main
        assert abs(gen._point_distance(parent, task.a)) < 1e-9
    assert max(tilts) <= 60.0 + 1e-6 and min(tilts) < 20.0 and max(tilts) > 45.0
    # Leaning toward, across and away from the robot all occur.
    assert min(leans) < 30.0 and max(leans) > 150.0 and any(60.0 < x < 120.0 for x in leans)
    lo, hi = {Layout.tomato: (78.0, 90.0), Layout.trellis: (0.0, 40.0), Layout.canopy: (0.0, 90.0)}[layout]
    assert lo - 1e-6 <= min(elevations) and max(elevations) <= hi + 1e-6
    if layout is Layout.canopy:  # any orientation: near-horizontal and near-vertical main branches
        assert min(elevations) < 20.0 and max(elevations) > 70.0
    if layout is Layout.trellis:
        assert min(elevations) < 10.0 and max(elevations) > 30.0


def test_approaches_cover_the_whole_circle():
    grid = gen._approach_grid(np.random.default_rng(0))
    thetas = sorted({round(t % (2 * math.pi), 9) for t, _ in grid})
    assert len(grid) == gen.APPROACHES * gen.ROLLS and len(thetas) == gen.APPROACHES
    gaps = np.diff(thetas + [thetas[0] + 2 * math.pi])
    assert np.allclose(gaps, 2 * math.pi / gen.APPROACHES)


def test_shortcut_is_greedy_and_keeps_blocked_corners():
    path = np.arange(7 * 9, dtype=float).reshape(9, 7)
    assert np.array_equal(gen.shortcut(path, lambda a, b: True), path[[0, -1]])
    only_neighbours = gen.shortcut(path, lambda a, b: abs(a[0] - b[0]) <= 7)
    assert np.array_equal(only_neighbours, path)


def test_json_is_sorted_rounded_and_round_trips(batch):
    for g in batch:
        text = g.to_json()
        data = json.loads(text)
        assert text == json.dumps(data, sort_keys=True, indent=1) + "\n"
        assert not re.search(r"\d\.\d{7,}", text)              # at most 6 decimals
        assert Scene.model_validate_json(text) == g.scene
        assert scene_to_json(data) == text


def test_generated_scenes_verified_independently(batch):
    from service.sim.checker import check_plan

    for g in batch:
        s, ext = g.scene, g.scene.generator
        assert ext["layout"] == g.layout.value and ext["regime"] == g.regime.value
        assert np.array_equal(np.asarray(ext["cutting_joints"]), g.cutting_q)
        assert np.array_equal(np.asarray(ext["witness_path"]), g.witness_path)
        q0 = np.asarray(s.start_joints)
        assert np.max(np.abs(q0 - np.asarray(gen.READY["panda"]))) <= gen.START_NOISE + 1e-6
        with World(s) as w:
            assert not w.in_collision(q0) and not w.in_contact_exact(q0), "start in collision"
        # The contract's checker, with the generator's stricter thresholds, accepts the witness path.
        res = check_plan(s, g.witness_path, delta=gen.CUT_DELTA, epsilon=gen.CUT_EPSILON)
        assert res.success, (s.id, res.message)
        assert np.array_equal(g.witness_path[-1], g.cutting_q)
        tb = s.target_branch
        assert np.linalg.norm(np.subtract(s.fruit.center, tb.b)) == pytest.approx(s.fruit.radius, abs=1e-5)
        t = np.dot(s.k - np.asarray(tb.b), np.subtract(tb.a, tb.b)) / np.sum(np.subtract(tb.a, tb.b) ** 2)
        assert 0.29 <= t <= 0.61
        assert _tilt_deg(s.v_b1) <= 60.0 + 1e-4


def test_regimes_differ_near_k(batch):
    for g in batch:
        s = g.scene
        obstacles = [ob.model_dump() for ob in s.obstacles]
        d = [gen._point_distance(ob, s.k) for ob in obstacles]
        if g.regime is Regime.simple:
            # Nothing within SIMPLE_CLEAR of k but the peduncle's own parent (the tomato's rachis).
            near = [ob for ob, x in zip(obstacles, d) if x < gen.SIMPLE_CLEAR]
            assert all(abs(gen._point_distance(ob, s.target_branch.a)) < 1e-5 for ob in near)
            assert len(near) <= 1
        else:
            # Clutter in every quadrant of the approach circle, and several obstacles close to k.
            assert gen.sector_coverage(obstacles, s.k, s.v_b1) == gen.SECTORS
            assert sum(x < gen.NEAR_RADIUS for x in d) >= 5


def test_same_seed_gives_identical_json(batch):
    for g in (batch[0], batch[4]):
        reg, i = g.regime, LAYOUTS.index(g.layout)
        again = generate_scene(scene_rng(123, f"pytest-{reg.value}", i), reg, g.scene.id, layout=g.layout)
        assert again.to_json() == g.to_json()
    other = generate_scene(scene_rng(124, "pytest-simple", 0), Regime.simple, batch[0].scene.id, layout=LAYOUTS[0])
    assert other.to_json() != batch[0].to_json()


def test_split_identical_whatever_the_workers(tmp_path):
    """Worker processes write the same files as the main process (OMPL is reseeded per search and ended by
    a count, never a clock)."""
    one, two = tmp_path / "one", tmp_path / "two"
    m1 = generate_split(5, one, workers=1, splits=["train", "experience"], limit=1)
    m2 = generate_split(5, two, workers=2, splits=["train", "experience"], limit=1)
    assert m1 == m2 and m1["total"] == 2
    for split in ("train", "experience"):
        names = sorted(p.name for p in (one / split).glob("*.json"))
        assert names == [f"{split}-0000.json"]
        match, mismatch, errors = filecmp.cmpfiles(one / split, two / split, names, shallow=False)
        assert not mismatch and not errors


def test_count_extends_a_split_behind_the_same_first_scenes(tmp_path, monkeypatch):
    """`count` replaces the split's size (here past it: the split is shrunk to one scene so that the test stays
    fast); scene i depends only on (seed, split, i), so the first scene is the same."""
    monkeypatch.setitem(gen.SPLITS, "train", (Regime.simple, 1))
    small, large = tmp_path / "small", tmp_path / "large"
    generate_split(5, small, splits=["train"])
    manifest = generate_split(5, large, splits=["train"], count=2)
    assert manifest["splits"]["train"]["count"] == 2
    assert sorted(p.name for p in (large / "train").glob("*.json")) == ["train-0000.json", "train-0001.json"]
    assert filecmp.cmp(small / "train" / "train-0000.json", large / "train" / "train-0000.json", shallow=False)
    for bad in (0, -3, 1.5):
        with pytest.raises(ValueError, match="count"):
            generate_split(5, large, splits=["train"], count=bad)


def test_failed_attempts_are_regenerated_and_counted(monkeypatch):
    real = gen.cutting_goals
    calls = {"n": 0}

    def flaky(world, rng):
        calls["n"] += 1
        if calls["n"] <= 2:
            rng.random()                     # consume the stream as a real failure would
            return []
        return real(world, rng)

    monkeypatch.setattr(gen, "cutting_goals", flaky)
    g = gen.generate_scene(scene_rng(5, "flaky", 0), Regime.simple, "flaky-0", layout=Layout.canopy)
    assert g.rejected == 2 and g.scene.generator["rejected"] == 2
    assert g.rejections == {"no_cutting_configuration": 2} == g.scene.generator["rejections"]
    assert gen.verify(g.scene, g.witness_path) is None
    calls["n"] = 0
    again = gen.generate_scene(scene_rng(5, "flaky", 0), Regime.simple, "flaky-0", layout=Layout.canopy)
    assert again.to_json() == g.to_json()


# -- the checked-in split -----------------------------------------------------------------------------

def _split_files():
    if not (DATA / "manifest.json").is_file():
        pytest.skip("data/scenes-v2 not generated (run `pickbrain scenes generate`)")
    return {s: sorted((DATA / s).glob("*.json")) for s in SPLITS}


def test_checked_in_split_matches_manifest():
    files = _split_files()
    manifest = json.loads((DATA / "manifest.json").read_text())
    for name, (regime, count) in SPLITS.items():
        assert len(files[name]) == count
        st = manifest["splits"][name]
        assert st["count"] == count and st["regime"] == regime.value
        assert [f.stem for f in files[name]] == [f"{name}-{i:04d}" for i in range(count)]
        assert sum(st["layouts"].values()) == count and set(st["layouts"]) == {lay.value for lay in LAYOUTS}
    assert manifest["total"] == 600


def test_checked_in_scenes_reverified_sample():
    files = _split_files()
    for name, fs in files.items():
        for i, f in enumerate(fs[::50]):
            s = Scene.model_validate_json(f.read_text())
            ext = s.generator
            assert s.id == f.stem and ext["regime"] == SPLITS[name][0].value
            assert ext["layout"] == LAYOUTS[(50 * i) % len(LAYOUTS)].value
            assert gen.verify(s, ext["witness_path"]) is None


def test_stats_tables_report_layouts_and_approach(batch, tmp_path):
    from service.cli.scenes import geometry_markdown, layout_markdown, scene_records, split_statistics, stats_markdown

    for g in batch:
        d = tmp_path / g.regime.value
        d.mkdir(exist_ok=True)
        (d / f"{g.scene.id}.json").write_text(g.to_json())
    records = scene_records(tmp_path)
    assert len(records) == len(batch) and all(0.0 <= r["approach_3d"] <= 180.0 for r in records)
    assert {r["layout"] for r in records} == {lay.value for lay in LAYOUTS}
    assert "agreement" in stats_markdown(split_statistics(records))
    assert "canopy 33 %" in geometry_markdown(records)
    assert len(layout_markdown(records).splitlines()) == 2 + len(batch)
