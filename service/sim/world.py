"""A scene loaded into the process's PyBullet client: FK, validated IK, collision and motion checks,
virtual execution of actions.

Several `World`s may share one client: each keeps its own obstacle bodies and only queries contacts
against them, so a worker can cache worlds for many scenes. The robot body is shared per robot kind.

What differs between users of a World is a constructor argument, never a subclass: the IK refinement
rounds, the collision margin of its checks, the goal region (`GoalRegion`: the contract's cutting-pose set
or a stricter one) and a `WorldStats` recorder of the time spent in IK and collision queries. Every planner,
the training environment, the API's workers and the benchmark harness build their worlds through one
factory, `WorldConfig.build` (`PLANNING` is the shared default), so that they plan under the same
conditions.
"""
from __future__ import annotations

import enum
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import pybullet

from service.scene.geometry import normalize, quat_angle, slerp, z_axis
from service.scene.models import BoxObstacle, CapsuleSegment, Scene, SphereObstacle
from service.scene.robots import ROBOTS, RobotSpec
from service.sim.client import get_client

MOTION_RESOLUTION = 0.01
"""Largest joint step (rad) between configurations checked along a segment, as the contract's checker."""
IK_POSITION_TOL = 1e-3
IK_ORIENTATION_TOL = 1e-2
CUT_DELTA = 0.02
CUT_EPSILON = 0.15
IK_REFINEMENTS = 4
"""IK refinement rounds of a plain World (the simulator's default, e.g. the scene generator's)."""
PLANNING_IK_REFINEMENTS = 12
"""IK refinement rounds of planning worlds (`PLANNING`). With 4, about one move in ten near the cutting pose
(wrist joint 6 near its limit) was refused with a 1-8 mm residual that 12 rounds remove; on 100 generated
simple scenes the scripted policy went from 84 to 91 successes. A further round runs only when the previous
one missed, so accepted moves cost the same."""
PLANNING_MARGIN = 1e-3
"""Collision margin (m) of every planner's checks. Contacts within ~1e-6 m of touching flicker between
Bullet's contact pass and the checker's getClosestPoints: on test-complex one plan's move passed
`in_collision` at margin 0 and failed the checker at -1e-6 m penetration. 1 mm absorbs that for every planner
alike (before: augment 0, original 1 mm, OMPL 2 mm)."""


@dataclass(frozen=True)
class GoalRegion:
    """The cutting-pose set: tool origin within `delta` (m) of k and |z_tool . v_b1| <= `epsilon`.
    The contract's thresholds by default; a request may ask for stricter ones, never looser."""

    delta: float = CUT_DELTA
    epsilon: float = CUT_EPSILON

    def __post_init__(self) -> None:
        if not (0 < self.delta <= CUT_DELTA and 0 < self.epsilon <= CUT_EPSILON):
            raise ValueError(f"goal region may only be stricter than the contract's (delta <= {CUT_DELTA}, "
                             f"epsilon <= {CUT_EPSILON}), got delta={self.delta}, epsilon={self.epsilon}")

    def contains(self, position: np.ndarray, z_tool: np.ndarray, k: np.ndarray, v_b1: np.ndarray) -> bool:
        """(3,) tool origin, (3,) unit approach axis, (3,) k, (3,) unit v_b1 -> inside the set?"""
        return (float(np.linalg.norm(np.asarray(position) - k)) <= self.delta
                and abs(float(np.dot(z_tool, v_b1))) <= self.epsilon)


@dataclass
class WorldStats:
    """Seconds spent inside a World's IK and collision queries, for a plan's `timing` (`ik`, `collision`)."""

    ik: float = 0.0
    collision: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {"ik": self.ik, "collision": self.collision}


@dataclass(frozen=True)
class Pose:
    position: np.ndarray
    """(3,) tool origin, world frame."""
    quaternion: np.ndarray
    """(4,) tool orientation [x, y, z, w], world frame."""

    @property
    def z(self) -> np.ndarray:
        return z_axis(self.quaternion)

    def as_list(self) -> list[float]:
        return [*map(float, self.position), *map(float, self.quaternion)]


class IKReason(str, enum.Enum):
    ok = "ok"
    not_converged = "not_converged"
    joint_limits = "joint_limits"


@dataclass(frozen=True)
class IKSolution:
    q: np.ndarray | None
    success: bool
    reason: IKReason
    position_error: float = math.inf
    orientation_error: float = math.inf


class ExecStatus(str, enum.Enum):
    valid = "valid"
    invalid_ik = "invalid_ik"
    collision = "collision"


@dataclass(frozen=True)
class Execution:
    status: ExecStatus
    q: np.ndarray
    """(7,) the configuration reached; on failure the configuration the move started from."""
    pose: Pose
    """Pose reached (on failure: the commanded pose)."""

    @property
    def valid(self) -> bool:
        return self.status is ExecStatus.valid


ROBOT_PARK = (0.0, 0.0, -100.0)
"""Where `World.robot_parked` moves the robot's base (the hand proxy parks at -50 m): far from every scene."""


class _Robot:
    """The robot body of one kind inside one client, with joint bookkeeping."""

    def __init__(self, client, spec: RobotSpec):
        self.client = client
        self.spec = spec
        self.body = client.loadURDF(spec.urdf, useFixedBase=True)
        names = {}
        self.movable: list[int] = []
        for j in range(client.getNumJoints(self.body)):
            info = client.getJointInfo(self.body, j)
            names[info[1].decode()] = j
            names[info[12].decode()] = j
            if info[2] != pybullet.JOINT_FIXED:
                self.movable.append(j)
        self.arm = [names[n] for n in spec.joint_names]
        self.tool = names[spec.tool_link]
        # IK returns one value per movable joint; arm joints are found at these positions.
        self.arm_in_movable = [self.movable.index(j) for j in self.arm]
        self.links = list(range(-1, client.getNumJoints(self.body)))
        self._q: list[float] | None = None
        self.home = client.getBasePositionAndOrientation(self.body)[0]
        """Where `loadURDF` put the base (identity orientation): the position of its inertial frame, 5 cm above the
        origin for the Panda, which is what `resetBasePositionAndOrientation` sets; `World.robot_parked` puts it
        back here."""

    def set(self, q: np.ndarray) -> None:
        # compared as a list of floats: np.array_equal costs more than the rest of a cached call
        v = np.asarray(q, dtype=float).tolist()
        if v == self._q:
            return
        # One multi-DoF call costs a fifth of seven resetJointState calls.
        self.client.resetJointStatesMultiDof(self.body, self.arm, [[x] for x in v])
        self._q = v

    def tool_pose(self) -> Pose:
        st = self.client.getLinkState(self.body, self.tool, computeForwardKinematics=True)
        return Pose(np.asarray(st[4]), np.asarray(st[5]))


_robots: dict[tuple[int, str], _Robot] = {}


def _robot_for(client, spec: RobotSpec) -> _Robot:
    key = (id(client), spec.name)
    if key not in _robots:
        _robots[key] = _Robot(client, spec)
    return _robots[key]


def forget_client(client) -> None:
    """Drop the robot bodies cached for a client about to be disconnected: the cache is keyed by id(client),
    which a later client may reuse."""
    for key in [k for k in _robots if k[0] == id(client)]:
        del _robots[key]


def _capsule_shape(client, seg: CapsuleSegment, visual: bool, color) -> tuple[int, int, list, list]:
    a, b = np.asarray(seg.a), np.asarray(seg.b)
    length = float(np.linalg.norm(b - a))
    # A PyBullet capsule's axis is its local z: rotate z onto (b - a).
    z = (b - a) / length
    axis = np.cross([0.0, 0.0, 1.0], z)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        quat = [0.0, 0.0, 0.0, 1.0] if z[2] > 0 else [1.0, 0.0, 0.0, 0.0]
    else:
        angle = math.atan2(s, z[2])
        quat = list(np.append(axis / s * math.sin(angle / 2), math.cos(angle / 2)))
    col = client.createCollisionShape(pybullet.GEOM_CAPSULE, radius=seg.radius, height=length)
    vis = client.createVisualShape(pybullet.GEOM_CAPSULE, radius=seg.radius, length=length,
                                   rgbaColor=color) if visual else -1
    return col, vis, list((a + b) / 2), quat


class World:
    """A scene in the simulator. Build with `World(scene)` (planners: `WorldConfig.build`); release with
    `close()`.

    ik_refinements: default IK refinement rounds; margin: default collision margin (m) of `in_collision`,
    `motion_free` and `execute`; goal: the set `is_cutting_pose` tests; stats: where IK and collision time
    is accumulated (a new recorder when None; callers may swap `world.stats` between plans)."""

    def __init__(self, scene: Scene, visual: bool = False, client=None, *, ik_refinements: int = IK_REFINEMENTS,
                 margin: float = 0.0, goal: GoalRegion = GoalRegion(), stats: WorldStats | None = None):
        if ik_refinements < 1:
            raise ValueError("ik_refinements must be >= 1")
        if not 0.0 <= margin < 0.02:
            raise ValueError("margin must be in [0, 0.02) m (Bullet's contact breaking threshold)")
        self.scene = scene
        self.client = client or get_client()
        self.ik_refinements = int(ik_refinements)
        self.margin = float(margin)
        self.goal = goal
        self.stats = stats if stats is not None else WorldStats()
        self.spec = ROBOTS[scene.robot]
        self.robot = _robot_for(self.client, self.spec)
        self.obstacle_bodies: list[int] = []
        self.free_bodies: list[int] = []
        self._build(visual)
        self._obstacle_set = frozenset(self.obstacle_bodies)

    def _add(self, col: int, vis: int, pos, quat) -> int:
        return self.client.createMultiBody(baseMass=0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                           basePosition=pos, baseOrientation=quat)

    def _build(self, visual: bool) -> None:
        c = self.client
        brown, green, red, orange = [0.45, 0.3, 0.15, 1], [0.2, 0.6, 0.2, 1], [0.85, 0.1, 0.1, 1], [0.95, 0.5, 0.1, 1]
        self.obstacle_bodies.append(self._add(*_capsule_shape(c, self.scene.main_branch, visual, brown)))
        for ob in self.scene.obstacles:
            if isinstance(ob, SphereObstacle):
                col = c.createCollisionShape(pybullet.GEOM_SPHERE, radius=ob.radius)
                vis = c.createVisualShape(pybullet.GEOM_SPHERE, radius=ob.radius, rgbaColor=orange) if visual else -1
                self.obstacle_bodies.append(self._add(col, vis, list(ob.center), [0, 0, 0, 1]))
            elif isinstance(ob, BoxObstacle):
                col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(ob.half_extents))
                vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(ob.half_extents),
                                          rgbaColor=green) if visual else -1
                self.obstacle_bodies.append(self._add(col, vis, list(ob.center), list(ob.quaternion)))
            else:
                self.obstacle_bodies.append(self._add(*_capsule_shape(c, ob, visual, brown)))
        if visual:
            # Fruit and target branch are drawn but never collide: the cutter must reach them.
            fr = self.scene.fruit
            vis = c.createVisualShape(pybullet.GEOM_SPHERE, radius=fr.radius, rgbaColor=red)
            self.free_bodies.append(c.createMultiBody(0, -1, vis, basePosition=list(fr.center)))
            _, vis, pos, quat = _capsule_shape(c, self.scene.target_branch, True, [0.3, 0.8, 0.3, 1])
            self.free_bodies.append(c.createMultiBody(0, -1, vis, basePosition=pos, baseOrientation=quat))

    def close(self) -> None:
        for b in self.obstacle_bodies + self.free_bodies:
            self.client.removeBody(b)
        self.obstacle_bodies, self.free_bodies = [], []

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextmanager
    def robot_parked(self):
        """Move the robot's base far below the scene for the block, and back: queries about other bodies in this
        client (the hand proxy of `service.baselines.ompl_planners`) then do not pay for the robot's own contact
        pairs, which Bullet computes on every collision pass (with the arm among the obstacles near k, a hand
        query cost up to six times as much on v2 `experience`). No robot query (FK, IK, collision) may run inside."""
        c, body = self.client, self.robot.body
        c.resetBasePositionAndOrientation(body, ROBOT_PARK, [0, 0, 0, 1])
        try:
            yield self
        finally:
            c.resetBasePositionAndOrientation(body, self.robot.home, [0, 0, 0, 1])

    # -- kinematics -------------------------------------------------------------------------------
    def fk(self, q: np.ndarray) -> Pose:
        """(7,) joint angles -> tool pose in the world frame."""
        self.robot.set(q)
        return self.robot.tool_pose()

    def ik(self, position: np.ndarray, quaternion: np.ndarray, seed: np.ndarray | None = None,
           refinements: int | None = None) -> IKSolution:
        """Tool pose -> joint angles, validated: limits, position and orientation residuals.

        PyBullet's IK starts from the simulated state and one call is often inaccurate, so it is
        refined from its own answer (up to `refinements` rounds, default the World's); the answer is then
        checked rather than trusted.
        """
        t = time.perf_counter()
        try:
            return self._ik(position, quaternion, seed, self.ik_refinements if refinements is None else refinements)
        finally:
            self.stats.ik += time.perf_counter() - t

    def _ik(self, position, quaternion, seed, refinements: int) -> IKSolution:
        position = np.asarray(position, float)
        quaternion = normalize(quaternion)
        q = np.asarray(self.spec.rest if seed is None else seed, float)
        best: IKSolution | None = None
        for _ in range(refinements):
            self.robot.set(q)
            sol = self.client.calculateInverseKinematics(
                self.robot.body, self.robot.tool, list(position), list(quaternion),
                maxNumIterations=60, residualThreshold=1e-6)
            q = np.asarray(sol, float)[self.robot.arm_in_movable]
            pose = self.fk(q)
            perr = float(np.linalg.norm(pose.position - position))
            oerr = quat_angle(pose.quaternion, quaternion)
            if perr <= IK_POSITION_TOL and oerr <= IK_ORIENTATION_TOL:
                # A converged answer outside the limits is final: refining from it clipped into the limits never
                # converged inside them (0 of 14,931 successes, in the approach choices of 30 v2 experience scenes
                # and the RL plans of 60 v2 train scenes, came after such an answer); the rounds cost ~2 ms a call.
                ok = self.spec.within_limits(q)
                return IKSolution(q, ok, IKReason.ok if ok else IKReason.joint_limits, perr, oerr)
            if best is None or perr < best.position_error:
                best = IKSolution(q, False, IKReason.not_converged, perr, oerr)
        return best  # type: ignore[return-value]

    def ik_restarts(self, position: np.ndarray, quaternion: np.ndarray, seeds: list[np.ndarray]) -> IKSolution:
        """First successful IK over several seeds (e.g. current q, rest pose, random)."""
        last = None
        for s in seeds:
            last = self.ik(position, quaternion, s)
            if last.success:
                return last
        return last  # type: ignore[return-value]

    # -- collision --------------------------------------------------------------------------------
    def in_collision(self, q: np.ndarray, margin: float | None = None) -> bool:
        """Does any robot link come within `margin` (m; default the World's) of an obstacle or the main
        branch at q?

        One broadphase pass plus a contact read is ~10x cheaper than getClosestPoints per body and
        agreed with it on every one of 500 random configurations (see tests); `margin` must stay
        below Bullet's contact breaking threshold (0.02 m).
        """
        t = time.perf_counter()
        try:
            return any(self._near_contacts(q, margin))
        finally:
            self.stats.collision += time.perf_counter() - t

    def contacts(self, q: np.ndarray, margin: float | None = None) -> set[tuple[int, int]]:
        """(robot link index, obstacle body) pairs within `margin` (m; default the World's) at q: which links come
        near what, where `in_collision` stops at the first (the same pass, the same bound on `margin`)."""
        t = time.perf_counter()
        try:
            return {(cp[3], cp[2]) for cp in self._near_contacts(q, margin)}
        finally:
            self.stats.collision += time.perf_counter() - t

    def _near_contacts(self, q: np.ndarray, margin: float | None):
        """One broadphase pass at q, then its robot-obstacle contact points within `margin`, read lazily so that
        `in_collision` stops at the first."""
        margin = self.margin if margin is None else margin
        self.robot.set(q)
        self.client.performCollisionDetection()
        return (cp for cp in self.client.getContactPoints(bodyA=self.robot.body)
                if cp[2] in self._obstacle_set and cp[8] <= margin)

    def in_contact_exact(self, q: np.ndarray) -> bool:
        """The contract's test: getClosestPoints at distance 0 against every obstacle body."""
        t = time.perf_counter()
        try:
            self.robot.set(q)
            return any(self.client.getClosestPoints(self.robot.body, b, 0.0) for b in self.obstacle_bodies)
        finally:
            self.stats.collision += time.perf_counter() - t

    def motion_free(self, q0: np.ndarray, q1: np.ndarray, resolution: float = MOTION_RESOLUTION,
                    margin: float | None = None) -> bool:
        """Is the straight joint-space segment q0 -> q1 collision-free at <= `resolution` rad steps?
        q0 itself is not checked (it is where the robot already is). The configurations are checked coarse to
        fine (`bisection_order`): the same set, so the same answer, but a blocked segment is usually found
        blocked after a few checks."""
        qs = interpolate(q0, q1, resolution)
        return not any(self.in_collision(qs[k], margin) for k in bisection_order(len(qs) - 1))

    def is_cutting_pose(self, q: np.ndarray) -> bool:
        """Is the tool at q inside the World's goal region?"""
        pose = self.fk(q)
        return self.goal.contains(pose.position, pose.z, self.scene.k, self.scene.v_b1)

    # -- virtual execution ------------------------------------------------------------------------
    def execute(self, q: np.ndarray, dp: np.ndarray, q_target: np.ndarray, lam: float, gamma: float,
                margin: float | None = None) -> Execution:
        """Virtually execute a = (dp, q_target) from configuration q (world frame).

        p' = p + lam * dp; q' = SLERP(q_tool, q_target, gamma); then IK seeded at q, and the joint
        segment q -> q' checked for collision (method decisions §6).
        """
        q = np.asarray(q, float)
        pose = self.fk(q)
        target = Pose(pose.position + lam * np.asarray(dp, float), slerp(pose.quaternion, q_target, gamma))
        sol = self.ik(target.position, target.quaternion, seed=q)
        if not sol.success:
            return Execution(ExecStatus.invalid_ik, q, target)
        if not self.motion_free(q, sol.q, margin=margin):
            return Execution(ExecStatus.collision, q, target)
        return Execution(ExecStatus.valid, sol.q, self.fk(sol.q))


@dataclass(frozen=True)
class WorldConfig:
    """How planning worlds are built: the one factory of every planner, the training environment, the API's
    workers and the benchmark harness (`PLANNING` is the shared default)."""

    ik_refinements: int = PLANNING_IK_REFINEMENTS
    margin: float = PLANNING_MARGIN
    """Collision margin (m). If the scene's start is within it of an obstacle, the world uses margin / 2,
    then 0 (the start must be a valid state for every planner); `World.margin` says which."""
    goal: GoalRegion = field(default_factory=GoalRegion)

    def build(self, scene: Scene, stats: WorldStats | None = None, client=None) -> World:
        world = World(scene, client=client, ik_refinements=self.ik_refinements, margin=self.margin,
                      goal=self.goal, stats=stats)
        start = np.asarray(scene.start_joints, float)
        for m in (self.margin, self.margin / 2, 0.0):
            world.margin = m
            if not world.in_collision(start):
                break
        return world


PLANNING = WorldConfig()
"""The planning conditions every planner is measured and served under (margin 1 mm, the contract's goal)."""


def interpolate(q0: np.ndarray, q1: np.ndarray, resolution: float = MOTION_RESOLUTION) -> np.ndarray:
    """Configurations from q0 to q1 inclusive with no joint moving more than `resolution` between
    neighbours. (7,), (7,) -> (n+1, 7)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    n = max(1, int(math.ceil(float(np.max(np.abs(q1 - q0))) / resolution - 1e-12)))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return q0 + t * (q1 - q0)


def bisection_order(n: int) -> list[int]:
    """Indices 1..n (n = last) in coarse-to-fine order: n, then midpoints of ever finer halvings."""
    order, seen = [n], {0, n}
    segments = [(0, n)]
    while segments:
        nxt = []
        for a, b in segments:
            if b - a < 2:
                continue
            m = (a + b) // 2
            if m not in seen:
                seen.add(m)
                order.append(m)
            nxt += [(a, m), (m, b)]
        segments = nxt
    return order
