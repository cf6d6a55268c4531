"""The service's use cases, run inside planning worker processes (`service.planning.pool`).

Each public function takes and returns plain, picklable data (scene documents as JSON dicts, results as
dicts), so the API process never holds a simulator object. Per worker process, `init_worker` creates the
simulator client and keeps:

- parsed scenes, their features and the Worlds built for them (LRU caches keyed by the scene's content id,
  `service.store.repository.scene_digest`). PyBullet's contact pass pays for every body in the client, so
  the World cache is small (`world_cache_size`) and is emptied before a planner that builds its own World
  (the OMPL baselines) runs;
- one retrieval index per robot (`FeatureIndex` over the store's experience features). Before every
  retrieval the worker reads a cheap version of the experience base (count and newest row) and rebuilds
  the index when it changed, so an experience uploaded through any replica sharing the database is found
  by the next retrieval everywhere;
- the actor (`models/actor.pt`), loaded once if the file exists.

A few use cases need no simulator and run in the calling process (`add_experience`,
`check_explore_params`, `seed_experience_base`).

Errors that are the caller's fault raise `BadInput(loc, msg)` (the API answers 422 with that loc); a
component that is not there (no actor file, a planner module missing) raises `Unavailable` (503).

Time accounting. Deadlines are `time.monotonic()` values (one clock for all processes on a host). Every
result carries `timing` with at least `policy`, `retrieval`, `ik`, `collision` and `queueing` (seconds),
plus `check` and `total` for plans. `ik` and `collision` are measured by wrapping `World.ik` and
`World.in_collision` / `World.in_contact_exact` for the duration of the call; a planner's own figures for
a key are kept where it reports one.

Plans are judged by the contract's checker (`service.sim.checker.check_plan`, from `joint_path` alone)
before a success is reported: a planner's success that the checker rejects is reported as a failure
(`details.check` says why). The planner gets the request's budget minus what has already passed (queueing)
and minus a reserve for the check, so the answer is ready by the deadline.
"""
from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import re
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from service.scene.models import Failure, Scene

log = logging.getLogger("pickbrain.usecases")

POLICY_PLANNERS = ("original", "augment")
TIMING_KEYS = ("policy", "retrieval", "ik", "collision", "queueing")
CHECK_RESERVE_FRACTION = 0.2
CHECK_RESERVE_MAX_S = 0.3
CHECK_RESERVE_MIN_S = 0.05
"""The planner gets the budget left minus clamp(0.2 x budget_s, 0.05, 0.3) s: time for what planners do after
their own clock stops (the OMPL baselines compute the tool path after `planning_time_s`), the contract check,
the tool path and the way back to the API process, so that the answer is in before the deadline."""
PROGRESS_INTERVAL_S = 0.5


# --- errors (picklable: every constructor argument is passed on to Exception) --------------------------


class UseCaseError(Exception):
    pass


class BadInput(UseCaseError):
    """The request names something impossible; `loc` is the field path inside the request body."""

    def __init__(self, loc: tuple, msg: str, kind: str = "value_error"):
        super().__init__(loc, msg, kind)
        self.loc, self.msg, self.kind = tuple(loc), msg, kind

    def __str__(self) -> str:
        return f"{'.'.join(map(str, self.loc))}: {self.msg}" if self.loc else self.msg


class Unavailable(UseCaseError):
    """A component the call needs is not there (the actor file, a planner's module)."""


# --- worker state -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerConfig:
    database_url: str
    model_path: str
    world_cache_size: int = 4


class _LRU(OrderedDict):
    def __init__(self, size: int, on_evict: Callable[[Any], None] | None = None):
        super().__init__()
        self.size, self.on_evict = size, on_evict

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = make()
        self[key] = value
        while len(self) > self.size:
            _, old = self.popitem(last=False)
            if self.on_evict:
                self.on_evict(old)
        return value

    def clear_all(self) -> None:
        while self:
            _, old = self.popitem(last=False)
            if self.on_evict:
                self.on_evict(old)


class _Index:
    """A robot's retrieval index and the base version it was built from."""

    def __init__(self):
        from service.experience.similarity import FeatureIndex

        self.index = FeatureIndex()
        self.version: tuple | None = None
        self.scene_of: dict[str, str] = {}


class _Worker:
    def __init__(self, config: WorkerConfig):
        from service.sim.client import get_client

        self.config = config
        self.pid = os.getpid()
        self.client = get_client()
        self.scenes = _LRU(64)
        self.features = _LRU(256)
        self.worlds = _LRU(max(1, config.world_cache_size), on_evict=lambda w: w.close())
        self.valid_starts: _LRU = _LRU(1024)
        self.experiences = _LRU(64)
        self.indexes: dict[str, _Index] = {}
        self.planners: dict[str, Any] = {}
        self._sessions = None
        self.actor, self.actor_error = None, None
        self._load_actor()
        self.primed = self._prime()

    def _load_actor(self) -> None:
        path = Path(self.config.model_path)
        if not path.exists():
            self.actor_error = f"{path} not found"
            return
        try:
            from service.planning.policy import cached_actor

            self.actor = cached_actor(str(path))
        except Exception as exc:  # a broken or incompatible file: reported by /readyz, never fatal
            self.actor_error = f"{path}: {type(exc).__name__}: {exc}"
            log.warning("actor not loaded: %s", self.actor_error)

    def _prime(self) -> dict[str, Any]:
        """Pay the one-off costs now rather than in the first request's budget: the robot's URDF in this
        client, an IK and a contact query, the feature code (OpenCV) and the planner modules (OMPL)."""
        from service.planning.planners import get_planner, planner_names
        from service.scene.features import compute_features
        from service.sim.world import World

        t = time.perf_counter()
        scene = Scene.model_validate(_PRIME_SCENE)
        q = np.asarray(scene.start_joints, float)
        with World(scene) as world:
            pose = world.fk(q)
            world.ik(pose.position, pose.quaternion, seed=q)
            world.in_collision(q)
            world.in_contact_exact(q)
        compute_features(scene)
        missing = {}
        for name in planner_names():
            if name in POLICY_PLANNERS:
                continue
            try:
                get_planner(name)
            except Exception as exc:  # reported when asked for
                missing[name] = f"{type(exc).__name__}: {exc}"
        if self.actor is not None:
            for name in POLICY_PLANNERS:
                with contextlib.suppress(Exception):  # reported when asked for
                    self.planner(name)
        # The first augment plan of a cold worker otherwise spends ~1 s of its budget opening the store and
        # building the retrieval index. An unmigrated store is not an error here: the first retrieve retries.
        from service.scene.robots import ROBOTS

        for robot in ROBOTS:
            with contextlib.suppress(Exception):
                self.index(robot)
        return {"seconds": round(time.perf_counter() - t, 3), "planners_missing": missing}

    @property
    def sessions(self):
        if self._sessions is None:
            from service.store.db import make_engine, make_session_factory

            self._sessions = make_session_factory(make_engine(self.config.database_url))
        return self._sessions

    # -- scenes and worlds ----------------------------------------------------------------------------
    def scene(self, scene_json: dict, digest: str) -> Scene:
        return self.scenes.get_or(digest, lambda: Scene.model_validate(scene_json))

    def world(self, digest: str, scene: Scene):
        from service.sim.world import World

        return self.worlds.get_or(digest, lambda: World(scene))

    def scene_features(self, digest: str, scene: Scene):
        from service.scene.features import compute_features

        return self.features.get_or(digest, lambda: compute_features(scene))

    def check_start(self, digest: str, scene: Scene) -> None:
        """BadInput naming start_joints if the start configuration touches an obstacle (the contract's test)."""
        if digest in self.valid_starts:
            self.valid_starts.move_to_end(digest)
            return
        world = self.world(digest, scene)
        if world.in_contact_exact(np.asarray(scene.start_joints, float)):
            raise BadInput(("scene", "start_joints"),
                           "start configuration in collision with an obstacle or the main branch")
        self.valid_starts.get_or(digest, lambda: True)

    # -- planners -------------------------------------------------------------------------------------
    def planner(self, name: str):
        if name in self.planners:
            return self.planners[name]
        from service.planning.planners import UnknownPlanner, get_planner

        if name == "augment":
            import service.planning.augment  # noqa: F401  (registers "augment" on import)
        if name in POLICY_PLANNERS and self.actor is None:
            raise Unavailable(f"actor not loaded ({self.actor_error}); planner {name!r} needs it")
        options = {"model_path": self.config.model_path} if name in POLICY_PLANNERS else {}
        try:
            planner = get_planner(name, **options)
        except UnknownPlanner as exc:
            raise BadInput(("planner",), str(exc)) from None
        except (ImportError, AttributeError) as exc:
            raise Unavailable(f"planner {name!r} is not available in this build ({exc})") from None
        self.planners[name] = planner
        return planner

    # -- experience base ------------------------------------------------------------------------------
    def index(self, robot: str) -> _Index:
        from service.store import repository as repo

        idx = self.indexes.setdefault(robot, _Index())
        with self.sessions() as session:
            version = _base_version(session, robot)
            if version != idx.version:
                fresh = _Index()
                rows = list(repo.iter_experience_features(session, robot))
                # ExperienceFeatures carries the hu/v_b1/v_b2/p_obs a FeatureIndex row is made of.
                fresh.index.add_many([r.id for r in rows], rows)
                fresh.scene_of = {r.id: r.source_scene_id for r in rows}
                fresh.version = version
                self.indexes[robot] = idx = fresh
                for eid in [e for e in self.experiences if e not in fresh.scene_of]:
                    del self.experiences[eid]
        return idx

    def experience(self, experience_id: str):
        from service.experience.experience import Experience
        from service.store import repository as repo

        def load():
            with self.sessions() as session:
                return Experience.from_dict(repo.get_experience(session, experience_id), validate=False)

        return self.experiences.get_or(experience_id, load)


_PRIME_SCENE = {
    "format": "pickbrain.scene/1", "id": "prime", "robot": "panda",
    "start_joints": [0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8],
    "fruit": {"center": [0.55, 0.05, 0.45], "radius": 0.012}, "operation_point": [0.567, 0.055, 0.496],
    "target_branch": {"a": [0.585, 0.06, 0.53], "b": [0.55, 0.05, 0.462], "radius": 0.002},
    "main_branch": {"a": [0.60, -0.20, 0.30], "b": [0.58, 0.30, 0.75], "radius": 0.012},
    "obstacles": [{"kind": "sphere", "center": [0.52, 0.08, 0.44], "radius": 0.012}],
}
"""A small valid scene that `_Worker._prime` builds once per worker."""


def _base_version(session, robot: str) -> tuple:
    """(count, newest id, newest created_at) of a robot's experiences: changes on every upload or delete."""
    from service.store import repository as repo

    n = repo.count_experiences(session, robot)
    if n == 0:
        return (0, None, None)
    newest = repo.list_experiences(session, robot=robot, limit=1, offset=n - 1)
    return (n, newest[0].id, newest[0].created_at) if newest else (n, None, None)


_W: _Worker | None = None


def init_worker(config: WorkerConfig) -> None:
    """ProcessPoolExecutor initializer: the process's simulator client, caches and actor. Never raises
    (a failing initializer would break the whole pool); problems are reported by `warm_up`."""
    global _W
    logging.basicConfig(level=logging.INFO, format="%(levelname)s [worker %(process)d] %(name)s: %(message)s")
    try:
        _W = _Worker(config)
    except Exception as exc:  # pragma: no cover - reported through warm_up
        log.exception("worker initialisation failed")
        _W = None
        globals()["_init_error"] = f"{type(exc).__name__}: {exc}"


def _worker() -> _Worker:
    if _W is None:
        raise Unavailable(f"planning worker not initialised: {globals().get('_init_error', 'init_worker not run')}")
    return _W


def warm_up() -> dict[str, Any]:
    """What this worker has: pid, simulator, actor. Holds the worker briefly so warm-up calls spread."""
    time.sleep(0.05)
    if _W is None:
        return {"pid": os.getpid(), "ok": False, "error": globals().get("_init_error", "not initialised")}
    return {"pid": _W.pid, "ok": True, "simulator": _W.client is not None, "actor_loaded": _W.actor is not None,
            "actor_error": _W.actor_error, "primed": _W.primed}


# --- timing ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _measure_world(timing: dict[str, float]) -> Iterator[None]:
    """Accumulate time inside World.ik into timing["ik"] and inside its collision queries into
    timing["collision"] while the block runs (class attributes patched; restored on exit)."""
    from service.sim.world import World

    originals = {name: getattr(World, name) for name in ("ik", "in_collision", "in_contact_exact")}
    depth = [0]

    def wrap(fn, key):
        @functools.wraps(fn)
        def inner(*a, **kw):
            if depth[0]:
                return fn(*a, **kw)
            depth[0] += 1
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                depth[0] -= 1
                timing[key] = timing.get(key, 0.0) + time.perf_counter() - t
        return inner

    World.ik = wrap(originals["ik"], "ik")
    World.in_collision = wrap(originals["in_collision"], "collision")
    World.in_contact_exact = wrap(originals["in_contact_exact"], "collision")
    try:
        yield
    finally:
        for name, fn in originals.items():
            setattr(World, name, fn)


def breakdown(measured: dict[str, float], reported: dict[str, float] | None = None) -> dict[str, float]:
    """The planner's own figures where it has them, the measured ones otherwise; every TIMING_KEY present."""
    out = {k: 0.0 for k in TIMING_KEYS}
    out.update(measured)
    for k, v in (reported or {}).items():
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[k] = float(v)
    return {k: round(v, 6) for k, v in out.items()}


# --- use cases -----------------------------------------------------------------------------------------


def validate_scene(scene_json: dict, digest: str) -> dict[str, Any]:
    """Checks that need the simulator (start configuration in collision)."""
    w = _worker()
    scene = w.scene(scene_json, digest)
    w.check_start(digest, scene)
    return {"scene_id": digest}


def _check_reserve(budget_s: float) -> float:
    return min(CHECK_RESERVE_MAX_S, max(CHECK_RESERVE_MIN_S, CHECK_RESERVE_FRACTION * budget_s))


_CHECK_TO_FAILURE = {
    "collision": Failure.collision,
    "joint_limits": Failure.invalid_ik,
}


def timeout_result(scene: Scene | dict, planner: str, timing: dict, reason: str, started: float) -> dict:
    start = scene.start_joints if isinstance(scene, Scene) else scene["start_joints"]
    sid = scene.id if isinstance(scene, Scene) else scene["id"]
    return {"scene_id": sid, "planner": planner, "success": False, "failure": Failure.timeout.value,
            "joint_path": [list(map(float, start))], "tool_path": [], "path_length_m": None,
            "planning_time_s": max(0.0, time.monotonic() - started), "steps": 0, "experience": None,
            "timing": timing, "details": {"reason": reason}}


def plan(req: dict[str, Any]) -> dict[str, Any]:
    """A whole plan for `req["scene"]` with `req["planner"]` by `req["deadline"]`.

    req: scene (JSON), digest, planner, budget_s, seed, deadline (monotonic), submitted (monotonic),
    delta, epsilon (checker thresholds; never looser than the contract's)."""
    from service.sim.checker import check_plan

    started = time.monotonic()
    measured: dict[str, float] = {"queueing": max(0.0, started - req["submitted"])}
    w = _worker()
    name, deadline = req["planner"], req["deadline"]
    scene = w.scene(req["scene"], req["digest"])
    w.check_start(req["digest"], scene)
    planner = w.planner(name)
    reserve = _check_reserve(req["budget_s"])
    budget = deadline - time.monotonic() - reserve
    if budget <= 0:
        measured["total"] = time.monotonic() - req["submitted"]
        return timeout_result(scene, name, breakdown(measured), "budget spent waiting for a worker", started)

    kwargs: dict[str, Any] = {}
    if name in POLICY_PLANNERS:
        kwargs["world"] = w.world(req["digest"], scene)
        if name == "augment":
            t = time.perf_counter()
            match = _top_match(w, req["digest"], scene)
            measured["retrieval"] = time.perf_counter() - t
            kwargs["experience"] = w.experience(match.id) if match is not None else None
            kwargs["similarity"] = float(match.similarity) if match is not None else None
    else:
        # Planners that build their own World: a clean client makes every contact query cheaper.
        w.worlds.clear_all()
    with _measure_world(measured):
        result = planner.plan(scene, budget_s=budget, seed=int(req["seed"]), **kwargs)
    out = result.model_dump(mode="json")
    out["planner"] = name

    # The contract's checker decides what is reported as a success.
    t = time.perf_counter()
    details = dict(out.get("details") or {})
    if out["success"]:
        check = check_plan(scene, out["joint_path"], delta=req["delta"], epsilon=req["epsilon"])
        details["check"] = check.to_dict()
        if check.success:
            out["path_length_m"] = check.path_length_m
        else:
            out["success"] = False
            out["failure"] = _CHECK_TO_FAILURE.get(check.failure.value, Failure.no_solution).value
            details["planner_claimed_success"] = True
    measured["check"] = time.perf_counter() - t
    if not out["tool_path"] and out["joint_path"] and req["digest"] in w.worlds:
        # Only with a World at hand: building one for a failed plan's start pose is not worth its time.
        world = w.world(req["digest"], scene)
        out["tool_path"] = [world.fk(np.asarray(q, float)).as_list() for q in out["joint_path"]]
    out["details"] = details
    measured["total"] = time.monotonic() - req["submitted"]
    out["timing"] = breakdown(measured, {k: v for k, v in (out.get("timing") or {}).items()
                                          if k not in ("queueing", "total", "check")})
    return out


def _top_match(w: _Worker, digest: str, scene: Scene):
    idx = w.index(scene.robot)
    matches = idx.index.top_k(w.scene_features(digest, scene), 1)
    return matches[0] if matches else None


def retrieve(req: dict[str, Any]) -> dict[str, Any]:
    """The k experiences most similar to the scene. req: scene, digest, k, submitted."""
    started = time.monotonic()
    measured = {"queueing": max(0.0, started - req["submitted"])}
    w = _worker()
    scene = w.scene(req["scene"], req["digest"])
    t = time.perf_counter()
    idx = w.index(scene.robot)
    matches = idx.index.top_k(w.scene_features(req["digest"], scene), int(req["k"]))
    measured["retrieval"] = time.perf_counter() - t
    return {"matches": [{"id": m.id, "scene_id": idx.scene_of.get(m.id), "similarity": round(float(m.similarity), 6)}
                        for m in matches],
            "timing": breakdown(measured)}


def step(req: dict[str, Any]) -> dict[str, Any]:
    """One stateless step of a policy planner from `req["joints"]`.

    req: scene, digest, joints, planner, seed, last_status, deadline, submitted. The answer's `joints` is
    where to go next (the given joints when the move was rejected); `action` is in the world frame: `dp` the
    tool displacement in metres (p' = p + dp) and `q` the target orientation the tool turns toward (SLERP
    by the policy's GAMMA per step); `action_local` is the raw 7-D action in the target frame. A
    `last_status` of "collision" or "invalid_ik" (the previous answer's `status`) makes the step what a
    rollout does after a rejected move: the collision flag of the observation set after a collision, and a
    seeded sample of the policy instead of its deterministic action (which would be rejected again)."""
    from service.agent.observation import GAMMA, LAMBDA, action_to_world, observe
    from service.planning.policy import PolicyRollout, StepContext, policy_chooser
    from service.scene.frames import scene_frame
    from service.sim.world import ExecStatus

    started = time.monotonic()
    measured: dict[str, float] = {"queueing": max(0.0, started - req["submitted"])}
    w = _worker()
    name = req["planner"]
    if name not in POLICY_PLANNERS:
        raise BadInput(("planner",), f"/v1/step needs a policy planner ({', '.join(POLICY_PLANNERS)}), got {name!r}")
    scene = w.scene(req["scene"], req["digest"])
    spec = scene.robot_spec
    q = np.asarray(req["joints"], float)
    if q.shape != (spec.dof,):
        raise BadInput(("joints",), f"expected {spec.dof} joint angles for {spec.name}, got {q.size}")
    for i, (v, lo, hi) in enumerate(zip(q, spec.lower, spec.upper)):
        if not lo <= v <= hi:
            raise BadInput(("joints", i), f"joints[{i}]={v} outside joint limits [{lo}, {hi}]")
    if w.actor is None:
        raise Unavailable(f"actor not loaded ({w.actor_error}); planner {name!r} needs it")
    world = w.world(req["digest"], scene)
    frame = scene_frame(scene)
    experience_ref = None
    if name == "augment":
        chooser = _augment_chooser(w, req, scene, measured)
        experience_ref = chooser.experience_ref
    else:
        chooser = policy_chooser(w.actor)
    rollout = PolicyRollout(chooser, name)
    rng = np.random.default_rng(int(req.get("seed") or 0))
    with _measure_world(measured):
        if world.is_cutting_pose(q):
            pose = world.fk(q)
            return {"joints": q.tolist(), "tool_pose": pose.as_list(),
                    "action": {"dp": [0.0, 0.0, 0.0], "q": pose.as_list()[3:]}, "source": "policy",
                    "rejections": 0, "in_risk_cell": False, "done": True, "success": True, "status": "valid",
                    "experience": experience_ref, "timing": breakdown(measured)}
        last = ExecStatus(req["last_status"]) if req.get("last_status") else None
        obs = observe(world, q, last is ExecStatus.collision, frame)
        ctx = StepContext(world, frame, q, obs, rng, 0, last, req["deadline"], measured)
        decision, ex = rollout.step(ctx)
        q_next = np.asarray(ex.q, float) if ex.valid else q
        pose = world.fk(q_next)
        success = bool(ex.valid and world.is_cutting_pose(q_next))
    dp, q_target = action_to_world(frame, decision.action)
    measured["total"] = time.monotonic() - req["submitted"]
    return {"joints": q_next.tolist(), "tool_pose": pose.as_list(),
            "action": {"dp": (LAMBDA * np.asarray(dp, float)).tolist(), "q": np.asarray(q_target, float).tolist()},
            "action_local": np.asarray(decision.action, float).tolist(), "slerp_gamma": GAMMA,
            "source": decision.source, "rejections": int(decision.rejections),
            "in_risk_cell": bool(decision.in_risk_cell), "done": success, "success": success,
            "status": ex.status.value,
            "experience": experience_ref, "timing": breakdown(measured)}


def _augment_chooser(w: _Worker, req: dict, scene: Scene, measured: dict):
    """The augment agent's per-step chooser (`service.planning.augment.augment_chooser`) with the scene's most
    similar experience; none when the base is empty or the planner's similarity gate rejects it."""
    try:
        from service.planning import augment
    except ImportError as exc:
        raise Unavailable(f"planner 'augment' is not available in this build ({exc})") from None
    t = time.perf_counter()
    match = _top_match(w, req["digest"], scene)
    measured["retrieval"] = time.perf_counter() - t
    experience = None
    if match is not None and (augment.DEFAULT_GATE is None or match.similarity >= augment.DEFAULT_GATE):
        experience = w.experience(match.id)
    chooser = augment.augment_chooser(w.actor, experience)
    chooser.experience_ref = ({"id": match.id, "similarity": round(float(match.similarity), 6)}
                              if match is not None else None)
    return chooser


def render(req: dict[str, Any]) -> bytes:
    """PNG of the scene, with the tool path of `req["joint_path"]` if given."""
    from service.sim.render import render_png

    w = _worker()
    scene = w.scene(req["scene"], req["digest"])
    return render_png(scene, req.get("joint_path"), int(req.get("width", 640)), int(req.get("height", 480)))


def build_experience(req: dict[str, Any]) -> dict[str, Any]:
    """Explore a scene (Algorithm 1) and store the experience; progress goes to the job row as it happens.

    req: job_id, scene, digest, seed, params (ExploreParams fields), experience_id (optional)."""
    from service.experience.experience import Experience, features_to_dict
    from service.experience.explore import ExploreParams, experience_document, explore
    from service.store import repository as repo

    w = _worker()
    job_id = req["job_id"]
    last = [0.0]

    def progress(fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - last[0] < PROGRESS_INTERVAL_S and fraction < 1.0:
            return
        last[0] = now
        with w.sessions() as session:
            repo.update_job(session, job_id, progress=min(1.0, max(0.0, float(fraction))) * 0.99, message=message)

    with w.sessions() as session:
        repo.update_job(session, job_id, status="running", progress=0.0, message="exploring")
    try:
        scene = w.scene(req["scene"], req["digest"])
        w.check_start(req["digest"], scene)
        params = ExploreParams.from_dict(req.get("params") or {})
        w.worlds.clear_all()  # explore builds its own World
        result = explore(scene, seed=int(req.get("seed", 0)), params=params, progress=progress,
                         features=w.scene_features(req["digest"], scene), exp_id=req.get("experience_id"))
        doc = experience_document(result)
        exp = Experience.from_dict(doc)
        with w.sessions() as session:
            summary = repo.add_experience(session, doc, features_to_dict(exp.features))
        out = {"experience_id": summary.id, "source_scene_id": summary.source_scene_id,
               "risk_cells": len(exp.cells), "path_cells": result.stats.get("path_length_cells"),
               "timing": result.stats.get("timing")}
        with w.sessions() as session:
            repo.update_job(session, job_id, status="done", progress=1.0, message="stored", result=out)
        return out
    except Exception as exc:
        msg = str(exc) if isinstance(exc, (UseCaseError, ValueError, repo.StoreError)) else f"{type(exc).__name__}: {exc}"
        with w.sessions() as session:
            repo.update_job(session, job_id, status="failed", message=msg[:2000])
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
    from service.experience.build import import_base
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
