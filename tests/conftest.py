"""Shared fixtures: contract scenes built by hand so tests do not depend on the generated dataset."""
from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from service.scene.models import Scene

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture
def scene_dict() -> dict:
    return copy.deepcopy(json.loads((FIXTURES / "orchard-0042.json").read_text()))


@pytest.fixture
def scene(scene_dict) -> Scene:
    return Scene.model_validate(scene_dict)


@pytest.fixture
def empty_scene(scene_dict) -> Scene:
    """The fixture scene with no obstacles; the main branch is kept (it is always an obstacle)."""
    scene_dict["obstacles"] = []
    return Scene.model_validate(scene_dict)
