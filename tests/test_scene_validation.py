"""One test per bad-input rule of the contract: each error names the offending field."""
from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError

from service.scene.models import Scene


def _error_text(d: dict) -> str:
    with pytest.raises(ValidationError) as exc:
        Scene.model_validate(d)
    return "\n".join(".".join(map(str, e["loc"])) + ": " + e["msg"] for e in exc.value.errors())


def test_valid_scene_round_trips_without_loss(scene_dict):
    scene = Scene.model_validate(scene_dict)
    again = Scene.model_validate_json(scene.model_dump_json())
    assert again == scene
    assert json.loads(again.model_dump_json()) == json.loads(scene.model_dump_json())


def test_extension_fields_survive_round_trip(scene_dict):
    scene_dict["meta"] = {"orchard": "north"}
    assert json.loads(Scene.model_validate(scene_dict).model_dump_json())["meta"] == {"orchard": "north"}


def test_wrong_format_tag(scene_dict):
    scene_dict["format"] = "pickbrain.scene/2"
    assert "format" in _error_text(scene_dict)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_number_names_field(scene_dict, bad):
    scene_dict["fruit"]["center"][1] = bad
    assert "fruit.center" in _error_text(scene_dict)


def test_non_finite_in_json_text(scene_dict):
    text = json.dumps(scene_dict).replace("0.567", "NaN")
    with pytest.raises(ValidationError) as exc:
        Scene.model_validate_json(text)
    assert "operation_point" in str(exc.value)


def test_radius_must_be_positive(scene_dict):
    scene_dict["obstacles"][1]["radius"] = 0.0
    assert "obstacles.1.sphere.radius" in _error_text(scene_dict)


def test_target_branch_radius_must_be_positive(scene_dict):
    scene_dict["target_branch"]["radius"] = -0.001
    assert "target_branch.radius" in _error_text(scene_dict)


def test_degenerate_capsule(scene_dict):
    scene_dict["obstacles"][0]["b"] = list(scene_dict["obstacles"][0]["a"])
    text = _error_text(scene_dict)
    assert "obstacles.0.capsule" in text and "degenerate" in text


def test_degenerate_main_branch(scene_dict):
    scene_dict["main_branch"]["b"] = list(scene_dict["main_branch"]["a"])
    assert "main_branch" in _error_text(scene_dict)


@pytest.mark.parametrize("q", [[0, 0, 0, 0.1], [0, 0, 0, 3.0]])
def test_bad_quaternion_norm(scene_dict, q):
    scene_dict["obstacles"][2]["quaternion"] = q
    assert "obstacles.2.box.quaternion" in _error_text(scene_dict)


def test_quaternion_is_normalised(scene_dict):
    scene_dict["obstacles"][2]["quaternion"] = [0, 0, 0, 1.5]
    assert Scene.model_validate(scene_dict).obstacles[2].quaternion == (0.0, 0.0, 0.0, 1.0)


def test_unknown_robot(scene_dict):
    scene_dict["robot"] = "ur5"
    assert "robot" in _error_text(scene_dict)


def test_too_many_obstacles(scene_dict):
    scene_dict["obstacles"] = [scene_dict["obstacles"][1]] * 513
    assert "obstacles" in _error_text(scene_dict)


def test_start_outside_joint_limits(scene_dict):
    scene_dict["start_joints"][3] = 0.5  # panda_joint4's upper limit is 0
    assert "start_joints[3]" in _error_text(scene_dict)


def test_start_wrong_length(scene_dict):
    scene_dict["start_joints"] = [0.0] * 6
    assert "start_joints" in _error_text(scene_dict)


def test_bad_id(scene_dict):
    scene_dict["id"] = "has space"
    assert "id" in _error_text(scene_dict)


def test_unknown_obstacle_kind(scene_dict):
    scene_dict["obstacles"][0]["kind"] = "cone"
    assert "obstacles.0" in _error_text(scene_dict)
