"""The service's use cases, run inside planning worker processes (`service.planning.pool`).

Each use case takes a typed, picklable task (`PlanTask`, `StepTask`, `RetrieveTask`, `RenderTask`, `BuildTask`:
scene documents as JSON dicts with their content id) and returns plain data, so the API process never holds a
simulator object. The process's state (simulator client, caches, actor, experience base) is its
`service.planning.worker.PlanningWorker`; a call's view of it is a `PlanContext` (`PlanningWorker.context`).
No use case knows a planner by name: `plan` runs any registered planner through `run_plan` (the benchmark
harness's path too), `step` any `StepPlanner`.

A few use cases need no simulator and run in the calling process (`add_experience`, `check_explore_params`,
`seed_experience_base`).

Errors that are the caller's fault raise `BadInput(loc, msg)` (the API answers 422 with that loc); a
component that is not there (no actor file, a planner module missing) raises `Unavailable` (503).

Time accounting. Deadlines are `time.monotonic()` values (one clock for all processes on a host). Every
result carries `timing` with at least `policy`, `retrieval`, `ik`, `collision` and `queueing` (seconds),
plus `check` and `total` for plans. `ik` and `collision` are what the planning World's `WorldStats`
recorded during the call; a planner's own figures for other keys are kept.

Plans are judged by the contract's checker (`service.sim.checker.check_plan`, from `joint_path` alone)
before a success is reported: a planner's success that the checker rejects is reported as a failure
(`details.check` says why). The planner gets the request's budget minus what has already passed (queueing)
and minus a reserve for the check, so the answer is ready by the deadline.
"""
from __future__ import annotations

import json
import logging
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.planning.context import PlanContext, run_plan
from service.planning.errors import BadInput, Unavailable, UseCaseError
from service.planning.planners import StepPlanner
from service.planning.worker import WorkerConfig, current, init_worker, warm_up
from service.scene.models import DEFAULT_RATE_HZ, Failure, PlanResult, Scene
from service.sim.world import GoalRegion

__all__ = ["BadInput", "Unavailable", "UseCaseError", "WorkerConfig", "init_worker", "warm_up",
           "PlanTask", "StepTask", "RetrieveTask", "RenderTask", "BuildTask",
           "plan", "step", "retrieve", "render", "build_experience", "validate_scene", "timeout_plan",
           "breakdown", "add_experience", "check_explore_params", "built_experience_id", "seed_experience_base",
           "loc_of_message"]

log = logging.getLogger("pickbrain.usecases")

TIMING_KEYS = ("policy", "retrieval", "ik", "collision", "queueing")
CHECK_RESERVE_FRACTION = 0.2
CHECK_RESERVE_MAX_S = 0.3
CHECK_RESERVE_MIN_S = 0.05
"""The planner gets the budget left minus clamp(0.2 x budget_s, 0.05, 0.3) s: time for what planners do after
their own clock stops (the OMPL baselines compute the tool path after `planning_time_s`), the contract check,
the tool path and the way back to the API process, so that the answer is in before the deadline."""
PROGRESS_INTERVAL_S = 0.5


# --- tasks ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanTask:
    scene: dict[str, Any]
    """The scene document (`pickbrain.scene/1`, validated by the API)."""
    digest: str
    """Its content id (`service.scene.models.scene_digest`): the key of the worker's caches."""
    planner: str
    budget_s: float
    seed: int
    deadline: float
    """time.monotonic() by which the answer must be back."""
    submitted: float
    """time.monotonic() of the request's arrival."""
    delta: float = GoalRegion().delta
    epsilon: float = GoalRegion().epsilon
    """Goal region of the plan (the contract's, or stricter)."""
    trajectory_rate_hz: float = DEFAULT_RATE_HZ
    speed_scale: float = 1.0
    """Sample rate and limit scaling of a successful plan's trajectory (`service.sim.trajectory`)."""


@dataclass(frozen=True)
class StepTask:
    scene: dict[str, Any]
    digest: str
    joints: list[float]
    planner: str
    deadline: float
    submitted: float
    seed: int | None = None
    last_status: str | None = None


@dataclass(frozen=True)
class RetrieveTask:
    scene: dict[str, Any]
    digest: str
    k: int
    submitted: float


@dataclass(frozen=True)
class RenderTask:
    scene: dict[str, Any]
    digest: str
    joint_path: list[list[float]] | None = None
    width: int = 640
    height: int = 480
    plan: dict[str, Any] | None = None
    """The plan result being pictured (planner, outcome, failure...), if any."""


@dataclass(frozen=True)
class BuildTask:
    job_id: str
    scene: dict[str, Any]
    digest: str
    seed: int = 0
    params: dict[str, Any] = field(default_factory=dict)
    experience_id: str | None = None


# --- results ---------------------------------------------------------------------------------------------


def breakdown(measured: dict[str, float], reported: dict[str, float] | None = None) -> dict[str, float]:
    """The planner's own figures where it has them, the measured ones otherwise; every TIMING_KEY present."""
    out = {k: 0.0 for k in TIMING_KEYS}
    out.update(measured)
    for k, v in (reported or {}).items():
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[k] = float(v)
    return {k: round(v, 6) for k, v in out.items()}


def timeout_plan(scene_doc: dict[str, Any], planner: str, timing: dict[str, float], reason: str,
                 started: float) -> dict[str, Any]:
    """The plan result of a request whose budget ran out before a planner answered."""
    scene = Scene.model_construct(id=scene_doc["id"], start_joints=scene_doc["start_joints"])
    result = PlanResult.failed(scene, planner, Failure.timeout, reason,
                               planning_time_s=max(0.0, time.monotonic() - started), timing=timing, steps=0)
    return result.model_dump(mode="json")


_CHECK_TO_FAILURE = {
    "collision": Failure.collision,
    "joint_limits": Failure.invalid_ik,
}


def _check_reserve(budget_s: float) -> float:
    return min(CHECK_RESERVE_MAX_S, max(CHECK_RESERVE_MIN_S, CHECK_RESERVE_FRACTION * budget_s))


# --- use cases -------------------------------------------------------------------------------------------


def validate_scene(scene_json: dict, digest: str) -> dict[str, Any]:
    """Checks that need the simulator (start configuration in collision)."""
    w = current()
    w.check_start(digest, w.scene(scene_json, digest))
    return {"scene_id": digest}


def plan(task: PlanTask) -> dict[str, Any]:
    """A whole plan of `task.scene` with `task.planner` by `task.deadline`, judged by the checker; a success
    carries its time-parameterised `trajectory` (`time_parameterize`, within the robot's published limits)."""
    from service.sim.checker import check_plan
    from service.sim.trajectory import TrajectoryError, time_parameterize

    started = time.monotonic()
    measured: dict[str, float] = {"queueing": max(0.0, started - task.submitted)}
    w = current()
    scene = w.scene(task.scene, task.digest)
    w.check_start(task.digest, scene)
    planner = w.planner(task.planner)
    budget = task.deadline - time.monotonic() - _check_reserve(task.budget_s)
    if budget <= 0:
        measured["total"] = time.monotonic() - task.submitted
        return timeout_plan(task.scene, task.planner, breakdown(measured), "budget spent waiting for a worker",
                            started)
    goal = GoalRegion(task.delta, task.epsilon)
    context = w.context(task.digest, scene.robot, goal)
    out = run_plan(planner, scene, budget_s=budget, seed=int(task.seed), context=context).model_dump(mode="json")
    out["planner"] = task.planner

    # The contract's checker decides what is reported as a success.
    t = time.perf_counter()
    details = dict(out.get("details") or {})
    if out["success"]:
        check = check_plan(scene, out["joint_path"], delta=goal.delta, epsilon=goal.epsilon)
        details["check"] = check.to_dict()
        if check.success:
            out["path_length_m"] = check.path_length_m
            t_traj = time.perf_counter()
            try:
                out["trajectory"] = time_parameterize(out["joint_path"], scene.robot_spec,
                                                      rate_hz=task.trajectory_rate_hz,
                                                      speed_scale=task.speed_scale).model_dump(mode="json")
            except TrajectoryError as exc:  # e.g. too many samples: the plan stays a success, untimed
                details["trajectory_error"] = {"kind": exc.kind.value, "message": exc.message}
            measured["trajectory"] = time.perf_counter() - t_traj
        else:
            out["success"] = False
            out["failure"] = _CHECK_TO_FAILURE.get(check.failure.value, Failure.no_solution).value
            details["planner_claimed_success"] = True
    measured["check"] = time.perf_counter() - t
    if not out["tool_path"] and out["joint_path"] and task.digest in w.worlds:
        # Only with a World at hand: building one for a failed plan's start pose is not worth its time.
        world = context.world(scene)
        out["tool_path"] = [world.fk(np.asarray(q, float)).as_list() for q in out["joint_path"]]
    out["details"] = details
    measured["total"] = time.monotonic() - task.submitted
    out["timing"] = breakdown(measured, {k: v for k, v in (out.get("timing") or {}).items()
                                          if k not in ("queueing", "total", "check")})
    return out


def retrieve(task: RetrieveTask) -> dict[str, Any]:
    """The k experiences most similar to the scene."""
    started = time.monotonic()
    measured = {"queueing": max(0.0, started - task.submitted)}
    w = current()
    scene = w.scene(task.scene, task.digest)
    t = time.perf_counter()
    base = w.base(scene.robot)
    matches = base.top_k(w.scene_features(task.digest, scene), int(task.k)) if len(base) else []
    measured["retrieval"] = time.perf_counter() - t
    return {"matches": [{"id": m.id, "scene_id": base.scene_of.get(m.id), "similarity": round(float(m.similarity), 6)}
                        for m in matches],
            "timing": breakdown(measured)}


def step(task: StepTask) -> dict[str, Any]:
    """One stateless step of a `StepPlanner` from `task.joints`.

    The answer's `joints` is where to go next (the given joints when the move was rejected); `action` is in the
    world frame: `dp` the tool displacement in metres (p' = p + dp) and `q` the target orientation the tool
    turns toward (SLERP by the policy's GAMMA per step); `action_local` is the raw 7-D action in the target
    frame. A `last_status` of "collision" or "invalid_ik" (the previous answer's `status`) makes the step what
    a rollout does after a rejected move: the collision flag of the observation set after a collision, and a
    seeded sample of the policy instead of its deterministic action (which would be rejected again)."""
    from service.agent.extension import scene_view
    from service.agent.observation import GAMMA, LAMBDA, action_to_world, observe
    from service.agent.rollout import PolicyRollout, StepContext
    from service.scene.frames import scene_frame
    from service.sim.world import ExecStatus

    started = time.monotonic()
    measured: dict[str, float] = {"queueing": max(0.0, started - task.submitted)}
    w = current()
    planner = w.planner(task.planner)
    if not isinstance(planner, StepPlanner):
        raise BadInput(("planner",), f"/v1/step needs a planner that decides single steps, got {task.planner!r}")
    scene = w.scene(task.scene, task.digest)
    spec = scene.robot_spec
    q = np.asarray(task.joints, float)
    if q.shape != (spec.dof,):
        raise BadInput(("joints",), f"expected {spec.dof} joint angles for {spec.name}, got {q.size}")
    for i, (v, lo, hi) in enumerate(zip(q, spec.lower, spec.upper)):
        if not lo <= v <= hi:
            raise BadInput(("joints", i), f"joints[{i}]={v} outside joint limits [{lo}, {hi}]")
    context = w.context(task.digest, scene.robot)
    chooser, retrieved = planner.chooser(scene, context)
    experience_ref = retrieved.ref.model_dump() if retrieved is not None else None
    world = context.world(scene)
    frame = scene_frame(scene)
    rng = np.random.default_rng(int(task.seed or 0))
    if world.is_cutting_pose(q):
        pose = world.fk(q)
        return {"joints": q.tolist(), "tool_pose": pose.as_list(),
                "action": {"dp": [0.0, 0.0, 0.0], "q": pose.as_list()[3:]}, "source": "policy",
                "rejections": 0, "in_risk_cell": False, "done": True, "success": True, "status": "valid",
                "experience": experience_ref, "timing": _step_timing(measured, context, task)}
    last = ExecStatus(task.last_status) if task.last_status else None
    extra, obs_frame = scene_view(context.policy().obs_extension, world, frame, task.deadline)
    obs = observe(world, q, last is ExecStatus.collision, obs_frame, extra)
    ctx = StepContext(world, frame, q, obs, rng, 0, last, task.deadline, context.timing)
    decision, ex = PolicyRollout(chooser, task.planner).step(ctx)
    q_next = np.asarray(ex.q, float) if ex.valid else q
    pose = world.fk(q_next)
    success = bool(ex.valid and world.is_cutting_pose(q_next))
    dp, q_target = action_to_world(frame, decision.action)
    return {"joints": q_next.tolist(), "tool_pose": pose.as_list(),
            "action": {"dp": (LAMBDA * np.asarray(dp, float)).tolist(), "q": np.asarray(q_target, float).tolist()},
            "action_local": np.asarray(decision.action, float).tolist(), "slerp_gamma": GAMMA,
            "source": decision.source, "rejections": int(decision.rejections),
            "in_risk_cell": bool(decision.in_risk_cell), "done": success, "success": success,
            "status": ex.status.value,
            "experience": experience_ref, "timing": _step_timing(measured, context, task)}


def _step_timing(measured: dict[str, float], context: PlanContext, task: StepTask) -> dict[str, float]:
    measured = {**measured, **context.timing, "ik": context.stats.ik, "collision": context.stats.collision,
                "total": time.monotonic() - task.submitted}
    return breakdown(measured)


def render(task: RenderTask) -> bytes:
    """PNG of the scene, with the tool path of `task.joint_path` and what `task.plan` says of itself if given."""
    from service.sim.render import render_png

    w = current()
    scene = w.scene(task.scene, task.digest)
    return render_png(scene, task.joint_path, int(task.width), int(task.height), plan=task.plan)


def build_experience(task: BuildTask) -> dict[str, Any]:
    """Explore a scene (Algorithm 1) and store the experience; progress goes to the job row as it happens."""
    from service.experience.experience import Experience, features_to_dict
    from service.experience.explore import ExploreParams, experience_document, explore
    from service.store import repository as repo

    w = current()
    last = [0.0]

    def progress(fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - last[0] < PROGRESS_INTERVAL_S and fraction < 1.0:
            return
        last[0] = now
        with w.sessions() as session:
            repo.update_job(session, task.job_id, progress=min(1.0, max(0.0, float(fraction))) * 0.99,
                            message=message)

    with w.sessions() as session:
        repo.update_job(session, task.job_id, status="running", progress=0.0, message="exploring")
    try:
        scene = w.scene(task.scene, task.digest)
        w.check_start(task.digest, scene)
        params = ExploreParams.from_dict(task.params or {})
        w.worlds.clear()  # explore builds its own World
        result = explore(scene, seed=int(task.seed), params=params, progress=progress,
                         features=w.scene_features(task.digest, scene), exp_id=task.experience_id)
        doc = experience_document(result)
        exp = Experience.from_dict(doc)
        with w.sessions() as session:
            summary = repo.add_experience(session, doc, features_to_dict(exp.features))
        out = {"experience_id": summary.id, "source_scene_id": summary.source_scene_id,
               "risk_cells": len(exp.cells), "path_cells": result.stats.get("path_length_cells"),
               "timing": result.stats.get("timing")}
        with w.sessions() as session:
            repo.update_job(session, task.job_id, status="done", progress=1.0, message="stored", result=out)
        return out
    except Exception as exc:
        msg = str(exc) if isinstance(exc, (UseCaseError, ValueError, repo.StoreError)) else f"{type(exc).__name__}: {exc}"
        with w.sessions() as session:
            repo.update_job(session, task.job_id, status="failed", message=msg[:2000])
        raise


# --- in-process use cases (no simulator) ---------------------------------------------------------------------

_LOC_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def loc_of_message(message: str) -> tuple:
    """'cells[2].position_gmm.weights: sum 0.9 is not 1' -> ("cells", 2, "position_gmm", "weights"): the field
    path the domain validators put before the first ': ' (empty when there is none)."""
    head, sep, _ = message.partition(": ")
    if not sep or " " in head:
        return ()
    loc: list[Any] = []
    for part in head.split("."):
        tokens = list(_LOC_TOKEN.finditer(part))
        if not tokens or "".join(t.group(0) for t in tokens) != part:
            return ()
        loc += [t.group(1) if t.group(1) else int(t.group(2)) for t in tokens]
    return tuple(loc)


def add_experience(session, doc: dict[str, Any]):
    """Validate a `pickbrain.experience/1` document in full (shapes, finite numbers, GMM weights summing to 1,
    symmetric positive definite covariances, unit quaternions) and store it as given; BadInput naming the
    field otherwise. Returns the store's summary (DuplicateError for an id already stored)."""
    from service.experience.experience import Experience, features_to_dict
    from service.store import repository as repo

    try:
        exp = Experience.from_dict(doc)
    except ValueError as exc:
        raise BadInput(loc_of_message(str(exc)), str(exc)) from None
    try:  # extension fields are stored as given, so they must be plain JSON too
        json.dumps(doc, allow_nan=False)
    except ValueError:
        raise BadInput((), "NaN or infinite numbers are not allowed") from None
    return repo.add_experience(session, doc, features_to_dict(exp.features))


def check_explore_params(params: dict[str, Any]) -> None:
    """BadInput naming `params` unless they are valid `ExploreParams` fields."""
    from service.experience.explore import ExploreParams

    try:
        ExploreParams.from_dict(params)
    except (TypeError, ValueError) as exc:
        raise BadInput(("params",), f"invalid exploration parameters: {exc}") from None


def built_experience_id(scene_id: str, requested: str | None = None) -> str:
    """The id a build of scene `scene_id` stores its experience under (default `exp-<scene id>`)."""
    from service.experience.explore import experience_id

    return requested or experience_id(scene_id)


def seed_experience_base(session, database_url: str, path: Path) -> str:
    """Load a shipped base file (`pickbrain.experience-base/1`) into an empty store; a sentence saying what
    happened."""
    from service.planning.experience_base import import_base
    from service.store import repository as repo

    count = repo.count_experiences(session)
    if count:
        return f"{count} experiences in the store"
    if not path.exists():
        return f"empty experience base: {path} not found"
    try:
        report = import_base(path, database_url)
    except (OSError, ValueError) as exc:
        log.error("seed experience base not loaded: %s", exc)
        return f"empty experience base: {path} not loaded ({exc})"
    log.info("loaded %d seed experiences from %s", len(report["imported"]), path)
    return f"{len(report['imported'])} experiences loaded from {path}"
