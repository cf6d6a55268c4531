"""The CLI as a user runs it (`check`, `render`, `scenes generate`): exit codes and messages."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "data" / "scenes" / "test-simple" / "test-simple-0000.json"


def _pickbrain(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def _plan(tmp_path: Path, joint_path: list) -> Path:
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"scene_id": "x", "planner": "witness", "success": True, "joint_path": joint_path,
                             "planning_time_s": 0.0}))
    return p


@pytest.fixture(scope="module")
def witness() -> list:
    """The generator's verified path to a cutting configuration (an optional field of its scenes)."""
    return json.loads(SCENE.read_text())["generator"]["witness_path"]


def test_check_accepts_a_valid_plan(tmp_path, witness):
    r = _pickbrain("check", str(SCENE), str(_plan(tmp_path, witness)))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("success")


def test_check_rejects_a_plan_that_stops_short(tmp_path, witness):
    r = _pickbrain("check", str(SCENE), str(_plan(tmp_path, witness[:1])), "--json")
    assert r.returncode == 1
    assert json.loads(r.stdout)["failure"] == "not_at_target"


def test_check_judges_from_the_joint_path_alone(tmp_path, witness):
    """The contract: any JSON object with a joint_path; every other field optional."""
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({"joint_path": witness}))
    r = _pickbrain("check", str(SCENE), str(bare))
    assert r.returncode == 0 and r.stdout.startswith("success"), r.stdout + r.stderr
    # a plan that claims success and fails is reported as such
    r = _pickbrain("check", str(SCENE), str(_plan(tmp_path, witness[:1])))
    assert r.returncode == 1 and r.stdout.startswith("failure (the plan claims success): not_at_target")
    for doc in ([witness], {"joint_path": "none"}, {"success": True}):
        bad = tmp_path / "bad-plan.json"
        bad.write_text(json.dumps(doc))
        r = _pickbrain("check", str(SCENE), str(bad))
        assert r.returncode == 2 and "joint_path" in r.stderr
    ragged = tmp_path / "ragged.json"
    ragged.write_text(json.dumps({"joint_path": [witness[0], [0.0, 1.0]]}))
    r = _pickbrain("check", str(SCENE), str(ragged), "--json")
    assert r.returncode == 1 and json.loads(r.stdout)["failure"] == "bad_shape"


def test_check_names_the_problem_in_a_bad_file(tmp_path, witness):
    bad = json.loads(SCENE.read_text())
    bad["fruit"]["radius"] = -1
    scene = tmp_path / "bad.json"
    scene.write_text(json.dumps(bad))
    r = _pickbrain("check", str(scene), str(_plan(tmp_path, witness)))
    assert r.returncode == 2
    assert "fruit.radius" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    missing = _pickbrain("check", str(tmp_path / "nope.json"), str(_plan(tmp_path, witness)))
    assert missing.returncode == 2 and "cannot read" in missing.stderr


def test_render_writes_a_png(tmp_path, witness):
    out = tmp_path / "scene.png"
    r = _pickbrain("render", str(SCENE), "--plan", str(_plan(tmp_path, witness)), "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, message", [(["--count", "0", "--out", "unused"], "--count must be >= 1"),
                                           (["--count", "5"], "would rewrite the checked-in split")])
def test_scenes_generate_refuses_a_bad_count(args, message):
    """Refused before anything is written (the second would rewrite data/scenes-v2)."""
    r = _pickbrain("scenes", "generate", "--split", "train", *args)
    assert r.returncode == 2 and message in r.stderr, r.stdout + r.stderr
    assert not (ROOT / "unused").exists()


@pytest.mark.parametrize("args, message", [(["--count", "0", "--out", "unused"], "--count must be >= 1"),
                                           (["--seed", "6"], "would rewrite the checked-in test set"),
                                           (["--count", "5"], "would rewrite the checked-in test set")])
def test_scenes_crops_refuses_to_rewrite_the_test_set(args, message):
    """Refused before anything is written: data/scenes-crops is what its manifest says."""
    before = (ROOT / "data" / "scenes-crops" / "manifest.json").read_text()
    r = _pickbrain("scenes", "crops", *args)
    assert r.returncode == 2 and message in r.stderr, r.stdout + r.stderr
    assert not (ROOT / "unused").exists()
    assert (ROOT / "data" / "scenes-crops" / "manifest.json").read_text() == before
