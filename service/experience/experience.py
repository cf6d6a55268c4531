"""Experiences E = (G, R_risk, [G_p^k], [G_q^k]) of the paper's §3.1.2 / §3.3, and their JSON document.

Frame: every position and orientation in an experience is expressed in the target frame T_k of its source scene
(method decisions §1; `service.scene.frames.TargetFrame`): risk-cell centres and the position GMMs are tool positions
in T_k (metres, origin at k), and the orientation GMMs are tool orientations relative to T_k
(R_local = R_k^T R_world, `TargetFrame.quat_to_local`). A retrieved experience is applied in the *new* scene's T_k,
which is what lets it transfer between similar scenes.

Each risk cell carries its own G_p and G_q: the cell the tool is in picks the sampling model (§3.4 step 1). The
builder leaves out risk cells where exploration found no valid pose; there no experience action exists and the policy
acts alone, exactly as outside every risk cell.

Document (`pickbrain.experience/1`), all numbers plain JSON:
    {"format": "pickbrain.experience/1", "id": str, "robot": str, "source_scene_id": str,
     "features": {"p_obs", "grid": [[0|1, ...], ...], "d_ave": float | null (null = infinite), "hu": [7],
                  "v_b1": [3], "v_b2": [3], "is_complex"},
     "cells": [{"index": [i, j, k], "center": [3], "size", "score", "val", "conn", "obs",
                "position_gmm": WeightedGMM.to_dict(), "orientation_gmm": QuaternionGMM.to_dict()}, ...]}
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Callable

import numpy as np

from service.experience.gmm import QuaternionGMM, WeightedGMM
from service.scene.features import SceneFeatures
from service.scene.robots import ROBOTS

EXPERIENCE_FORMAT = "pickbrain.experience/1"
ID_PATTERN = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
UNIT_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class RiskCell:
    """One risk cell R_k (Score(R_k) <= eta) of the source scene's cell grid, with its sampling models."""

    index: tuple[int, int, int]
    """(i, j, k) of the cell in the workspace decomposition."""
    center: np.ndarray
    """(3,) centre of the cube in T_k, metres."""
    size: float
    """Edge length of the cube, metres."""
    score: float
    """Score(R_k) of the primary exploration (§3.3, from VAL, CONN and OBS); risk cells have Score <= eta."""
    val: float
    """VAL: share of sampled poses with an IK solution and no collision, in [0, 1]."""
    conn: float
    """CONN: share of connections to the next cell that are collision-free, in [0, 1]."""
    obs: float
    """OBS: obstacle volume ratio of the cell, in [0, 1]."""
    position_gmm: WeightedGMM
    """G_p^k over tool positions in T_k, d = 3."""
    orientation_gmm: QuaternionGMM
    """G_q^k over tool orientations relative to T_k."""

    def to_dict(self) -> dict[str, Any]:
        return {"index": [int(i) for i in self.index], "center": self.center.tolist(), "size": float(self.size),
                "score": float(self.score), "val": float(self.val), "conn": float(self.conn), "obs": float(self.obs),
                "position_gmm": self.position_gmm.to_dict(), "orientation_gmm": self.orientation_gmm.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RiskCell":
        """Parse without validating the numbers (see `validate`)."""
        index = _field(d, "index")
        if not (isinstance(index, list) and len(index) == 3 and all(isinstance(i, int) for i in index)):
            raise ValueError(f"index: expected 3 integers, got {index!r}")
        return cls(index=(index[0], index[1], index[2]), center=_floats(d, "center", (3,)),
                   size=_number(d, "size"), score=_number(d, "score"), val=_number(d, "val"),
                   conn=_number(d, "conn"), obs=_number(d, "obs"),
                   position_gmm=_parse_object(lambda g: WeightedGMM.from_dict(g, validate=False),
                                              _field(d, "position_gmm"), "position_gmm"),
                   orientation_gmm=_parse_object(lambda g: QuaternionGMM.from_dict(g, validate=False),
                                                 _field(d, "orientation_gmm"), "orientation_gmm"))

    def validate(self) -> None:
        if len(self.index) != 3 or not all(isinstance(i, (int, np.integer)) for i in self.index):
            raise ValueError(f"index: expected 3 integers, got {self.index!r}")
        if self.center.shape != (3,) or not np.all(np.isfinite(self.center)):
            raise ValueError("center: expected 3 finite numbers")
        if not (math.isfinite(self.size) and self.size > 0):
            raise ValueError(f"size: must be finite and > 0, got {self.size}")
        if not math.isfinite(self.score):
            raise ValueError(f"score: must be finite, got {self.score}")
        for name in ("val", "conn", "obs"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: must lie in [0, 1], got {getattr(self, name)}")
        for name in ("position_gmm", "orientation_gmm"):
            try:
                getattr(self, name).validate()
            except ValueError as e:
                raise ValueError(f"{name}.{e}") from None
        if self.position_gmm.dim != 3:
            raise ValueError(f"position_gmm.means: expected d = 3, got {self.position_gmm.dim}")


@dataclass(frozen=True, eq=False)
class Experience:
    """One scene-experience bundle; everything geometric is in the source scene's T_k (module docstring)."""

    id: str
    robot: str
    source_scene_id: str
    features: SceneFeatures
    """Features of the source scene, the retrieval key."""
    cells: tuple[RiskCell, ...]

    @cached_property
    def _cell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, 3) centres and (R,) half sizes of the cells."""
        return (np.array([c.center for c in self.cells]).reshape(-1, 3),
                np.array([0.5 * c.size for c in self.cells]))

    def cell_of(self, point_local: np.ndarray) -> RiskCell | None:
        """The risk cell containing a T_k point (3,), or None outside every risk cell.

        The cell of nearest centre in the max-norm (scaled by its half size), if within it: a point on a face
        shared by two cells gets one of them and, unlike a strict per-cube test, never falls into a rounding gap
        between them."""
        if not self.cells:
            return None
        centers, half = self._cell_bounds
        r = np.max(np.abs(np.asarray(point_local, dtype=float) - centers), axis=1) / half
        i = int(np.argmin(r))
        return self.cells[i] if r[i] <= 1.0 + 1e-9 else None

    def to_dict(self) -> dict[str, Any]:
        return {"format": EXPERIENCE_FORMAT, "id": self.id, "robot": self.robot,
                "source_scene_id": self.source_scene_id, "features": features_to_dict(self.features),
                "cells": [c.to_dict() for c in self.cells]}

    @classmethod
    def from_dict(cls, d: dict[str, Any], validate: bool = True) -> "Experience":
        """Parse a `pickbrain.experience/1` document; ValueError naming the field (e.g. `cells[2].size: ...`)."""
        if not isinstance(d, dict):
            raise ValueError("experience: expected a JSON object")
        if d.get("format") != EXPERIENCE_FORMAT:
            raise ValueError(f"format: expected {EXPERIENCE_FORMAT!r}, got {d.get('format')!r}")
        cells = _field(d, "cells")
        if not isinstance(cells, list):
            raise ValueError("cells: expected a list")
        e = cls(id=_string(d, "id"), robot=_string(d, "robot"), source_scene_id=_string(d, "source_scene_id"),
                features=_parse_object(features_from_dict, _field(d, "features"), "features"),
                cells=tuple(_parse_object(RiskCell.from_dict, c, f"cells[{i}]") for i, c in enumerate(cells)))
        if validate:
            e.validate()
        return e

    def validate(self) -> None:
        """Raise ValueError naming the field unless ids, robot, features and every cell and GMM are valid."""
        for name in ("id", "source_scene_id"):
            value = getattr(self, name)
            if not ID_PATTERN.match(value):
                raise ValueError(f"{name}: expected 1 to 64 characters of A-Z a-z 0-9 . _ -, got {value!r}")
        if self.robot not in ROBOTS:
            raise ValueError(f"robot: unknown robot {self.robot!r}; known: {sorted(ROBOTS)}")
        try:
            validate_features(self.features)
        except ValueError as e:
            raise ValueError(f"features.{e}") from None
        seen: set[tuple[int, int, int]] = set()
        for i, c in enumerate(self.cells):
            try:
                c.validate()
            except ValueError as e:
                raise ValueError(f"cells[{i}].{e}") from None
            if c.index in seen:
                raise ValueError(f"cells[{i}].index: {list(c.index)} appears twice")
            seen.add(c.index)


def features_to_dict(f: SceneFeatures) -> dict[str, Any]:
    """SceneFeatures -> plain JSON; an infinite d_ave (no obstacle cell) becomes null, as in the store."""
    return {"p_obs": float(f.p_obs), "grid": np.asarray(f.grid).astype(int).tolist(),
            "d_ave": float(f.d_ave) if math.isfinite(f.d_ave) else None,
            "hu": np.asarray(f.hu, float).tolist(), "v_b1": np.asarray(f.v_b1, float).tolist(),
            "v_b2": np.asarray(f.v_b2, float).tolist(), "is_complex": bool(f.is_complex)}


def features_from_dict(d: dict[str, Any]) -> SceneFeatures:
    grid = _field(d, "grid")
    try:
        grid = np.asarray(grid, dtype=np.int64)
    except (TypeError, ValueError):
        raise ValueError("grid: expected a list of lists of 0/1") from None
    if grid.ndim != 2 or not np.all((grid == 0) | (grid == 1)):
        raise ValueError("grid: expected a list of lists of 0/1")
    d_ave = _field(d, "d_ave")
    is_complex = _field(d, "is_complex")
    if not isinstance(is_complex, bool):
        raise ValueError(f"is_complex: expected true or false, got {is_complex!r}")
    return SceneFeatures(p_obs=_number(d, "p_obs"), grid=grid.astype(np.uint8),
                         d_ave=math.inf if d_ave is None else _number(d, "d_ave"),
                         hu=_floats(d, "hu", (7,)), v_b1=_floats(d, "v_b1", (3,)), v_b2=_floats(d, "v_b2", (3,)),
                         is_complex=is_complex)


def validate_features(f: SceneFeatures) -> None:
    if not 0.0 <= f.p_obs <= 1.0:
        raise ValueError(f"p_obs: must lie in [0, 1], got {f.p_obs}")
    if not (f.d_ave >= 0.0):
        raise ValueError(f"d_ave: must be >= 0 (or infinite), got {f.d_ave}")
    if np.shape(f.hu) != (7,) or not np.all(np.isfinite(f.hu)):
        raise ValueError("hu: expected 7 finite numbers")
    for name in ("v_b1", "v_b2"):
        v = np.asarray(getattr(f, name), float)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or abs(np.linalg.norm(v) - 1.0) > UNIT_TOL:
            raise ValueError(f"{name}: expected a unit 3-vector (tol {UNIT_TOL})")


def _field(d: dict[str, Any], key: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ValueError(f"{key}: missing")
    return d[key]


def _parse_object(parse: Callable[[dict[str, Any]], Any], value: Any, path: str) -> Any:
    """parse(value) with path prefixed to any error, so messages read like `cells[2].position_gmm.weights: ...`."""
    if not isinstance(value, dict):
        raise ValueError(f"{path}: expected an object")
    try:
        return parse(value)
    except ValueError as e:
        raise ValueError(f"{path}.{e}") from None


def _string(d: dict[str, Any], key: str) -> str:
    v = _field(d, key)
    if not isinstance(v, str):
        raise ValueError(f"{key}: expected a string, got {v!r}")
    return v


def _number(d: dict[str, Any], key: str) -> float:
    v = _field(d, key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{key}: expected a finite number, got {v!r}")
    return float(v)


def _floats(d: dict[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(_field(d, key), dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{key}: expected {shape} numbers") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{key}: expected {shape} finite numbers")
    return a
