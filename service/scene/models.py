"""Pydantic models of the wire contract (`shared/contract/README.md`): scenes and plan results.

Validation is strict and every error names the field, so the API can answer 422 with a useful message.
Checks that need the simulator (start configuration in collision) live in `service.planning`.
"""
from __future__ import annotations

import enum
import hashlib
import json
import math
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from service.scene.robots import ROBOTS

SCENE_FORMAT = "pickbrain.scene/1"
MAX_OBSTACLES = 512
MIN_CAPSULE_LENGTH = 1e-6

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


def _positive(v: float) -> float:
    if not v > 0.0:
        raise ValueError("must be > 0")
    return v


def _check_capsule(a: Vec3, b: Vec3) -> None:
    if math.dist(a, b) < MIN_CAPSULE_LENGTH:
        raise ValueError(f"degenerate capsule: |b - a| < {MIN_CAPSULE_LENGTH} m")


def normalize_quaternion(q: Quat) -> Quat:
    """Unit quaternion from a near-unit one; norms outside [0.5, 2] are bad input."""
    n = math.sqrt(sum(c * c for c in q))
    if not 0.5 <= n <= 2.0:
        raise ValueError(f"quaternion norm {n:.3g} outside [0.5, 2]")
    return tuple(c / n for c in q)  # type: ignore[return-value]


class Fruit(_Strict):
    center: Vec3
    radius: float

    _r = field_validator("radius")(_positive)


class CapsuleSegment(_Strict):
    """A branch: capsule from `a` to `b`."""

    a: Vec3
    b: Vec3
    radius: float

    _r = field_validator("radius")(_positive)

    @model_validator(mode="after")
    def _not_degenerate(self) -> "CapsuleSegment":
        _check_capsule(self.a, self.b)
        return self

    @property
    def direction(self) -> np.ndarray:
        """Unit vector (b - a)/|b - a|, shape (3,)."""
        d = np.subtract(self.b, self.a)
        return d / np.linalg.norm(d)


class CapsuleObstacle(CapsuleSegment):
    kind: Literal["capsule"]


class SphereObstacle(_Strict):
    kind: Literal["sphere"]
    center: Vec3
    radius: float

    _r = field_validator("radius")(_positive)


class BoxObstacle(_Strict):
    kind: Literal["box"]
    center: Vec3
    half_extents: Vec3
    quaternion: Quat = (0.0, 0.0, 0.0, 1.0)

    @field_validator("half_extents")
    @classmethod
    def _positive_extents(cls, v: Vec3) -> Vec3:
        if min(v) <= 0.0:
            raise ValueError("every half extent must be > 0")
        return v

    @field_validator("quaternion")
    @classmethod
    def _unit(cls, v: Quat) -> Quat:
        return normalize_quaternion(v)


Obstacle = Annotated[Union[CapsuleObstacle, SphereObstacle, BoxObstacle], Field(discriminator="kind")]


class Scene(BaseModel):
    """A picking task G = {f, k, b1, b2} plus obstacles and the robot's start configuration."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False, frozen=True)

    format: Literal["pickbrain.scene/1"]
    id: str = Field(pattern=r"^[A-Za-z0-9._-]{1,64}$")
    robot: str = "panda"
    start_joints: list[float]
    fruit: Fruit
    operation_point: Vec3
    target_branch: CapsuleSegment
    main_branch: CapsuleSegment
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=MAX_OBSTACLES)

    @field_validator("robot")
    @classmethod
    def _known_robot(cls, v: str) -> str:
        if v not in ROBOTS:
            raise ValueError(f"unknown robot {v!r}; known: {sorted(ROBOTS)}")
        return v

    @field_validator("start_joints")
    @classmethod
    def _start_within_limits(cls, q: list[float], info: ValidationInfo) -> list[float]:
        # `robot` is declared first, so it is validated (or missing, if it was bad) by now.
        if "robot" not in info.data:
            return q
        spec = ROBOTS[info.data["robot"]]
        if len(q) != spec.dof:
            raise ValueError(f"start_joints: expected {spec.dof} joint angles for {spec.name}, got {len(q)}")
        for i, (v, lo, hi) in enumerate(zip(q, spec.lower, spec.upper)):
            if not lo <= v <= hi:
                raise ValueError(f"start_joints[{i}]={v} outside joint limits [{lo}, {hi}]")
        return q

    @property
    def k(self) -> np.ndarray:
        return np.asarray(self.operation_point, dtype=float)

    @property
    def v_b1(self) -> np.ndarray:
        return self.target_branch.direction

    @property
    def v_b2(self) -> np.ndarray:
        return self.main_branch.direction

    @property
    def robot_spec(self):
        return ROBOTS[self.robot]


class Failure(str, enum.Enum):
    collision = "collision"
    invalid_ik = "invalid_ik"
    max_steps = "max_steps"
    timeout = "timeout"
    no_solution = "no_solution"


class ExperienceRef(BaseModel):
    id: str
    similarity: float


DEFAULT_RATE_HZ = 250.0
"""Trajectory samples per second: a 250 Hz stream feeds 100 Hz to 1 kHz controllers (ask for the controller's
own rate). Defined with the model, so that the API validates requests without importing the simulator."""
MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 1000.0
"""Franka's joint controller runs at 1 kHz; finer samples would not be consumed."""


class Trajectory(BaseModel):
    """The joint path timed for a joint controller (`service.sim.trajectory.time_parameterize`).

    n samples at times `t` [s] (shape (n,), from 0 to `duration_s`, every 1/`rate_hz` s, the last interval
    shorter); positions `q` [rad], velocities `qd` [rad/s], accelerations `qdd` [rad/s^2], each (n, dof).
    `q[0]` is the path's first waypoint, `q[-1]` its last; every `q` lies on the piecewise-linear joint path.
    """

    model_config = ConfigDict(extra="allow")

    t: list[float]
    q: list[list[float]]
    qd: list[list[float]]
    qdd: list[list[float]]
    duration_s: float
    rate_hz: float | None = None
    speed_scale: float | None = None
    """Factor in (0, 1] on the robot's limits (velocity x s, acceleration x s^2, jerk x s^3): 1/s times slower."""


class PlanResult(BaseModel):
    """What `/v1/plan` returns. Extra fields beyond the contract are optional extensions."""

    model_config = ConfigDict(extra="allow")

    scene_id: str
    planner: str
    success: bool
    failure: Failure | None = None
    joint_path: list[list[float]]
    tool_path: list[list[float]] = Field(default_factory=list)
    path_length_m: float | None = None
    planning_time_s: float
    steps: int | None = None
    experience: ExperienceRef | None = None
    timing: dict[str, float] = Field(default_factory=dict)
    """Time breakdown in seconds (policy, retrieval, ik, collision, queueing, ...)."""
    details: dict[str, Any] = Field(default_factory=dict)
    """Planner-specific information (e.g. whether path simplification was used)."""
    trajectory: Trajectory | None = None
    """On success: `joint_path` timed within the robot's joint velocity, acceleration and jerk limits."""

    @classmethod
    def failed(cls, scene: "Scene", planner: str, failure: Failure, reason: str, *,
               joint_path: list[list[float]] | None = None, planning_time_s: float = 0.0,
               timing: dict[str, float] | None = None, details: dict[str, Any] | None = None,
               steps: int | None = None) -> "PlanResult":
        """The one way to build a failed plan: `joint_path` defaults to [start_joints]; `details.reason` says
        why."""
        return cls(scene_id=scene.id, planner=planner, success=False, failure=failure,
                   joint_path=joint_path if joint_path is not None else [list(map(float, scene.start_joints))],
                   planning_time_s=planning_time_s, steps=steps, timing=dict(timing or {}),
                   details={**(details or {}), "reason": reason})


def load_scene(path: str) -> Scene:
    with open(path, "rb") as f:
        return Scene.model_validate_json(f.read())


def scene_digest(scene: dict[str, Any]) -> str:
    """sha256 hex of the canonical JSON (sorted keys, no spaces, UTF-8); NaN or infinity is a ValueError. The
    content id of a scene: the store's key and the workers' and the choice memo's cache key."""
    canonical = json.dumps(scene, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()
