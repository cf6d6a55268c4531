"""The other-crops probe generator (`service.dataset.crops`): layout geometry, verified solvability, determinism,
and the checked-in set (data/scenes-crops) re-verified.

One scene per layout and regime costs ~0.2 s simple, ~0.5 s complex; they are made once for the module."""
from __future__ import annotations

import filecmp
import json
import math
from pathlib import Path

import numpy as np
import pytest

import service.dataset.generator as gen
from service.dataset.crops import LAYOUTS, CropLayout, crop_scene, generate_crops
from service.dataset.generator import Regime, scene_to_json
from service.scene.models import Scene
from service.sim.checker import check_plan
from service.sim.world import World

DATA = Path(__file__).resolve().parents[1] / "data" / "scenes-crops"


@pytest.fixture(scope="module")
def batch():
    """Scenes 0-4 of each regime (one per layout) of seed 11."""
    return [(reg, i, *crop_scene(11, reg, i)) for reg in Regime for i in range(len(LAYOUTS))]


def _azimuth_deg(k) -> float:
    return abs(math.degrees(math.atan2(k[1], k[0])))


def test_scenes_are_contract_scenes_with_a_verified_witness(batch):
    for reg, i, data, _ in batch:
        s = Scene.model_validate(data)
        ext = s.generator
        assert ext["layout"] == LAYOUTS[i].value and ext["regime"] == reg.value and ext["name"] == "crops"
        q0 = np.asarray(s.start_joints)
        with World(s) as w:
            assert not w.in_collision(q0, 0.0) and not w.in_contact_exact(q0)
        res = check_plan(s, np.asarray(ext["witness_path"]), delta=gen.CUT_DELTA, epsilon=gen.CUT_EPSILON)
        assert res.success, (s.id, res.message)
        for ob in data["obstacles"]:  # nothing grows into the fruit or the peduncle
            assert gen.protected_ok(ob, gen.Task(k=s.k, a=np.asarray(s.target_branch.a),
                                                  b=np.asarray(s.target_branch.b), fruit_radius=s.fruit.radius))


def test_layouts_keep_their_own_geometry(batch):
    by = {(reg, LAYOUTS[i]): Scene.model_validate(data) for reg, i, data, _ in batch}
    for reg in Regime:
        assert _azimuth_deg(by[reg, CropLayout.beside].k) >= 65 - 1e-6       # beside the robot: outside v2's 60 deg
        assert by[reg, CropLayout.pergola].k[2] >= 0.5 - 1e-6               # high, under a canopy
        # low, under the gutter's edge: k0 <= 0.45 m, the edge <= 8 cm above it, k >= 3 cm down a truss leaning
        # at most 55 deg from gravity
        assert by[reg, CropLayout.tabletop].k[2] <= 0.45 + 0.08 + 0.006 - 0.03 * math.cos(math.radians(55)) + 1e-6
        assert any(ob.kind == "box" and max(ob.half_extents) >= 0.4 - 1e-9
                   for ob in by[reg, CropLayout.tabletop].obstacles)        # the gutter
        assert any(ob.kind == "capsule" and ob.radius >= 0.03 - 1e-9
                   for ob in by[reg, CropLayout.spindle].obstacles)         # the trunk
        assert by[reg, CropLayout.spindle].fruit.radius >= 0.035 - 1e-9


def test_complex_scenes_have_clutter_nearer_k(batch):
    def nearest(data):
        k = np.asarray(data["operation_point"])
        return min(gen._point_distance(ob, k) for ob in data["obstacles"])

    simple = [nearest(d) for reg, _, d, _ in batch if reg is Regime.simple]
    complex_ = [nearest(d) for reg, _, d, _ in batch if reg is Regime.complex]
    assert np.median(complex_) < np.median(simple)


def test_same_seed_same_scene_other_seed_another(batch):
    reg, i, data, rejections = batch[0]
    again, rej2 = crop_scene(11, reg, i)
    assert scene_to_json(again) == scene_to_json(data) and rej2 == rejections
    assert scene_to_json(crop_scene(12, reg, i)[0]) != scene_to_json(data)


def test_set_identical_whatever_the_workers(tmp_path):
    m1 = generate_crops(3, tmp_path / "one", count=2, workers=1)
    m2 = generate_crops(3, tmp_path / "two", count=2, workers=2)
    assert m1 == m2
    for reg in ("simple", "complex"):
        names = sorted(p.name for p in (tmp_path / "one" / reg).glob("*.json"))
        assert names == [f"crops-{reg}-0000.json", f"crops-{reg}-0001.json"]
        _, mismatch, errors = filecmp.cmpfiles(tmp_path / "one" / reg, tmp_path / "two" / reg, names, shallow=False)
        assert not mismatch and not errors


@pytest.mark.skipif(not DATA.exists(), reason="data/scenes-crops not checked out")
def test_checked_in_set_matches_its_manifest_and_reverifies():
    manifest = json.loads((DATA / "manifest.json").read_text())
    for reg in ("simple", "complex"):
        files = sorted((DATA / reg).glob("*.json"))
        assert len(files) == manifest["count"] == manifest["regimes"][reg]["count"]
        for f in files[::9]:
            s = Scene.model_validate_json(f.read_text())
            assert s.id == f.stem and gen.verify(s, s.generator["witness_path"]) is None
