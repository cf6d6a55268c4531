"""Procedural scene generator: determinism, independently re-checked guarantees, regime vs rule.

The agreement test reads the checked-in split under data/scenes (600 scenes; generating 80 here would
take longer than the suite's budget) and is skipped when it is missing.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from service.dataset.generator import SPLITS, Regime, generate_scene, scene_rng, scene_to_json
from service.scene.models import Scene
from service.sim.world import World

DATA = Path(__file__).resolve().parents[1] / "data" / "scenes"


@pytest.fixture(scope="module")
def batch():
    """Two scenes per regime, generated once for the module."""
    return [generate_scene(scene_rng(123, f"test-{reg.value}", i), reg, f"t-{reg.value}-{i}")
            for reg in (Regime.simple, Regime.complex) for i in range(2)]


def test_same_seed_gives_identical_json(batch):
    for g in (batch[0], batch[2]):
        reg, i = g.regime, int(g.scene.id.rsplit("-", 1)[1])
        again = generate_scene(scene_rng(123, f"test-{reg.value}", i), reg, g.scene.id)
        assert again.to_json() == g.to_json()
        assert again.rejected == g.rejected
    other = generate_scene(scene_rng(124, "test-simple", 0), Regime.simple, batch[0].scene.id)
    assert other.to_json() != batch[0].to_json()


def test_json_is_sorted_rounded_and_round_trips(batch):
    for g in batch:
        text = g.to_json()
        data = json.loads(text)
        assert text == json.dumps(data, sort_keys=True, indent=1) + "\n"
        assert not re.search(r"\d\.\d{7,}", text)              # at most 6 decimals
        again = Scene.model_validate_json(text)
        assert again == g.scene
        assert scene_to_json(data) == text


def _independent_check(scene: Scene, q_cut) -> None:
    spec = scene.robot_spec
    with World(scene) as w:
        q0 = np.asarray(scene.start_joints)
        assert spec.within_limits(q0)
        assert not w.in_collision(q0) and not w.in_contact_exact(q0), "start in collision"
        q = np.asarray(q_cut, float)
        assert spec.within_limits(q)
        assert not w.in_collision(q, margin=0.0) and not w.in_contact_exact(q), "cut in collision"
        pose = w.fk(q)
        assert np.linalg.norm(pose.position - scene.k) <= 0.01
        assert abs(float(pose.z @ scene.v_b1)) <= 0.1


def test_generated_scenes_verified_independently(batch):
    from service.sim.checker import check_plan

    for g in batch:
        s = g.scene
        _independent_check(s, g.cutting_q)
        assert np.array_equal(np.asarray(s.generator["cutting_joints"]), g.cutting_q)
        assert len(s.obstacles) <= 512
        # b1 runs from the main branch (a) to the fruit (b); k lies on it; the fruit hangs at b.
        tb = s.target_branch
        assert np.linalg.norm(np.subtract(s.fruit.center, tb.b)) == pytest.approx(s.fruit.radius, abs=1e-5)
        t = np.dot(s.k - np.asarray(tb.b), np.subtract(tb.a, tb.b)) / np.sum(np.subtract(tb.a, tb.b) ** 2)
        assert 0.29 <= t <= 0.61
        # The witness path is a plan the contract's checker accepts.
        res = check_plan(s, g.witness_path)
        assert res.success, res.message


def test_regimes_differ_near_k(batch):
    from service.dataset.generator import _point_distance

    for g in batch:
        d = [_point_distance(ob.model_dump(), g.scene.k) for ob in g.scene.obstacles]
        if g.regime is Regime.simple:
            assert min(d, default=1.0) >= 0.1 - 1e-6
        else:
            assert sum(x < 0.05 for x in d) >= 5


def _split_files():
    if not (DATA / "manifest.json").is_file():
        pytest.skip("data/scenes not generated (run `pickbrain scenes generate`)")
    return {s: sorted((DATA / s).glob("*.json")) for s in SPLITS}


def test_checked_in_split_matches_manifest():
    files = _split_files()
    manifest = json.loads((DATA / "manifest.json").read_text())
    for name, (regime, count) in SPLITS.items():
        assert len(files[name]) == count
        assert manifest["splits"][name]["count"] == count
        assert manifest["splits"][name]["regime"] == regime.value
        assert [f.stem for f in files[name]] == [f"{name}-{i:04d}" for i in range(count)]
    assert manifest["total"] == 600


def test_checked_in_scenes_reverified_sample():
    files = _split_files()
    for name, fs in files.items():
        for f in fs[::25]:
            s = Scene.model_validate_json(f.read_text())
            assert s.id == f.stem and s.generator["regime"] == SPLITS[name][0].value
            _independent_check(s, s.generator["cutting_joints"])


def test_regime_agrees_with_complexity_rule():
    from service.scene.features import compute_features

    files = _split_files()
    agree = total = 0
    per_regime = {Regime.simple: [0, 0], Regime.complex: [0, 0]}
    for name, fs in files.items():
        regime = SPLITS[name][0]
        for f in fs:
            rule = compute_features(Scene.model_validate_json(f.read_text())).is_complex
            ok = rule == (regime is Regime.complex)
            agree += ok
            total += 1
            per_regime[regime][0] += ok
            per_regime[regime][1] += 1
    assert total == 600
    assert agree / total >= 0.95, (agree, total)
    for regime, (a, n) in per_regime.items():
        assert n >= 40 and a / n >= 0.9, (regime, a, n)


def test_failed_attempts_are_regenerated_and_counted(monkeypatch):
    import service.dataset.generator as gen

    real = gen._find_cut
    calls = {"n": 0}

    def flaky(world, q0, rng, *a, **kw):
        calls["n"] += 1
        if calls["n"] <= 2:
            rng.random()                     # consume the stream as a real failure would
            raise gen._Reject("forced")
        return real(world, q0, rng, *a, **kw)

    monkeypatch.setattr(gen, "_find_cut", flaky)
    g = gen.generate_scene(scene_rng(5, "flaky", 0), Regime.simple, "flaky-0")
    assert g.rejected == 2 and g.scene.generator["rejected"] == 2
    _independent_check(g.scene, g.cutting_q)
    calls["n"] = 0
    assert gen.generate_scene(scene_rng(5, "flaky", 0), Regime.simple, "flaky-0").to_json() == g.to_json()
