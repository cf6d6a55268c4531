"""Procedural orchard scenes and the paper's dataset split (§4.1): 400 simple + 200 complex scenes."""
from service.dataset.generator import (GeneratedScene, Regime, SPLITS, generate_scene, generate_split,
                                       scene_rng, scene_to_json)

__all__ = ["GeneratedScene", "Regime", "SPLITS", "generate_scene", "generate_split", "scene_rng", "scene_to_json"]
