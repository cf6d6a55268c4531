"""Sampling-based baselines from OMPL (paper §4.1): RRT-Connect, RRT*, BIT* and AORRTC.

Problem set-up, identical for every algorithm:

- **Space**: the robot's 7-D joint space (`ob.RealVectorStateSpace`) bounded by its joint limits.
- **State validity**: within the limits and ``not World.in_collision(q)`` at the planning World's collision
  margin (`context.world(scene)`, built by the one factory every planner uses: `service.sim.world.PLANNING`,
  1 mm; lowered to 0.5 mm, then 0 for a scene whose start is within it; `details["margin_m"]` says which).
- **Motion validity**: a Python `ob.MotionValidator` that checks exactly the configurations the checker
  will check, ``service.sim.world.interpolate(q0, q1, 0.01)`` (no joint moves more than 0.01 rad between
  neighbours), in coarse-to-fine (bisection) order so that blocked motions are rejected early. OMPL's
  default discrete validator with a longest-valid-segment fraction would step in the L2 metric, checking
  up to ~2.6x as many states for the same per-joint resolution.
- **Goal**: the cutting-pose set, not one configuration: the World's goal region (`World.goal`, the checker's
  set: tool within delta of k, |z_tool . v_b1| <= epsilon), the same region the RL agents stop in. Within the
  budget (`goal_fraction` of it, up to `goal_fraction_max` while nothing was found) we sample tool poses of
  that region (`sample_cutting_goals`): a grid at its centre first (origin at k, z_tool orthogonal to v_b1,
  the approach angle theta about v_b1 where theta = 0 is the approach from the robot's side, along -x of the
  target frame T_k: the whole circle every 30 deg, robot side first; a roll psi about the approach axis: 8
  values), then draws over the whole region (theta uniform on the circle, roll uniform, the approach tilted
  toward v_b1 and the origin
  offset from k, both uniform within the region shrunk by IK's tolerances). A pose whose hand touches an
  obstacle is dropped before any IK (`HandProxy`: a parked copy of the robot whose tool-rigid links are
  put at the pose; ~0.5 ms a pose against 2-6 ms an IK call, and in the complex scenes over 90 % of the
  poses are blocked, so several times more poses are tried in the same time).
  After the grid, half the poses are local perturbations (N(0, 0.08) rad in approach angle, N(0, 0.12)
  in roll, N(0, 0.03) rad in tilt, N(0, 4 mm) in offset) of the 8 blocked poses whose hand penetrates least, a search guided by penetration depth
  into the narrow gaps: on the first 40 `experience` scenes (2 seeds) the worst case fell from 1221
  poses (and one scene with no goal in 4 s) to 248. The free poses are solved by `World.ik` from
  start_joints, the rest pose (or a goal found earlier) and a random configuration; a solution is kept if
  it is within limits, collision-free (at the margin), in the goal region (`World.is_cutting_pose`) and
  >= 0.1 rad from the kept ones. All kept ones go into an
  `ob.GoalStates`. Goal sampling time counts in `planning_time_s`.
- **Optimisation objective**: OMPL's default (joint-space path length). RRT*, BIT* and AORRTC are
  anytime: they use the whole search budget (minus `simplify_fraction` reserved for simplification);
  RRT-Connect stops at its first solution.
- **Parameters**: OMPL's defaults except the maximum extension (`DEFAULT_RANGE`): RRT-Connect 0.1 rad
  and AORRTC 0.25 rad instead of 0.2 x the space's extent (2.9 rad). The cutting configurations sit in
  narrow, hand-shaped gaps of the clutter and a tree only grows out of one in short steps (OMPL's
  RRT-Connect does not keep partial extensions). Chosen on the first 16 scenes of the `experience` split
  (complex regime, never a test split), 2 s, seed 0, on a loaded 2-core machine: RRT-Connect solved
  1/2/3/6/7/9/9 of 16 with range default/1.0/0.5/0.25/0.15/0.1/0.05; AORRTC 7/4/10/9 with
  default/0.5/0.25/0.1. RRT* solved 0/16 with the default, 0.5, 0.25 and 0.1, so it keeps OMPL's;
  BIT* (no range) solved 0, 0 and 1 of 16 with 100 (default), 30 and 300 samples per batch: default.
- **Simplification** (optional, on by default): ``ss.simplifySolution`` in the remaining budget, less
  an estimate of the re-verification time. The returned path is re-verified at the checker's
  configurations (the simplifier subdivides and smooths segments) and the shortest verified candidate
  (simplified or raw) is returned; `details["simplified"]` says which.
- **Tool-path shortcut** (`shortcut_s`, off for the plain baselines; `auto` uses it instead of OMPL's
  simplifier): `service.sim.shortcut.shortcut_tool_path` on the verified path for at most `shortcut_s`: greedy
  shortcuts, a switch to another configuration of the goal set, then partial shortcuts, all for the tool path
  the checker measures (`details["shortcut"]`).
- **Start path** (`plan(..., start_path=)`, `auto` passes the augment agent's or the dry run's executed moves;
  `plan(..., goals=)` takes known cutting configurations, `auto`'s approach choice's, first in the goal set): a valid path
  from start_joints that stopped short of the goal. Every configuration of it is an OMPL start state
  (`addStartState`), so the trees grow from all of them, and a solution rooted at one is returned behind the
  part of the start path leading there; the straight-line check to the goals is also tried from its end,
  for every algorithm. Its own segments are not re-verified (its maker checked them as the checker does).
- **Budget**: the search gets OMPL's timed termination condition (the budget left after goal sampling,
  less `simplify_fraction` for anytime planners), ending `end_reserve_s` before the deadline; in addition the
  validity callbacks raise `_Abort` at that end (during simplification: at the end less the verification
  estimate). nanobind carries
  it through OMPL's C++ frames, so an overrunning simplifier and a planner that ignores its termination
  condition (AORRTC often does: 36 of its 100 test-complex searches) both stop (`details["aborted"]`); a
  solution the aborted planner had already reported is still used if it passes re-verification (34 of
  those 36 did, 2 did not), else the plan is a `timeout`. What runs after that end is the
  re-verification of the path (tens of ms) and, outside `planning_time_s`, the tool path.
- **AORRTC workaround**: OMPL 2.0.1's AORRTC returns a zero-length goal-to-goal path, or loops, when the
  start connects straight to a goal (ompl/ompl#1420; fix pending in #1471). Its straight-line check is
  therefore done here first (shortest collision-free straight motion to a goal; `details
  ["direct_connection"]`), and AORRTC only runs when there is none. The straight motion is returned as
  is (AORRTC would go on optimising toward other goals): 89 of the 100 test-simple plans and 6 of the
  100 test-complex ones are such direct connections.
- **Result**: the contract's `PlanResult`. `joint_path` starts at start_joints (OMPL copies the start
  state exactly) and ends at one of the goal states. Approximate OMPL solutions are failures
  (`no_solution`); OMPL's TIMEOUT (nothing found) is `timeout`; no valid cutting configuration found is
  `invalid_ik`. `planning_time_s` is wall clock from the call until the joint path exists (world
  construction, goal sampling, search and simplification); tool path / length computation afterwards is
  in `timing["postprocess_s"]`.
- **Seeds**: OMPL's global seed generator is reseeded with ``seed + 1`` (OMPL ignores 0) right before the
  planner and its samplers are built (`ompl.util.RNG.setSeed`), and goal sampling uses
  ``numpy.random.default_rng(seed)``; reruns reproduce up to the iterations a wall-clock budget allows.

AIT* (the paper's fourth baseline) is not exposed by OMPL 2.0.1's Python bindings (``dir(ompl.geometric)``
has AORRTC, BFMT, BITstar, BKPIECE1, FMT, InformedRRTstar, KPIECE1, LBKPIECE1, PRM, PRMstar, RRT,
RRTConnect, RRTstar, SORRTstar — no AITstar/EITstar/ABITstar); AORRTC (asymptotically optimal
RRT-Connect, new in OMPL 2.0) stands in as the fourth, anytime-optimal planner.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any, Sequence

import numpy as np
import pybullet

from service.scene.features import ObstacleArrays
from service.scene.frames import scene_frame
from service.scene.geometry import matrix_to_quat, quat_to_matrix
from service.scene.models import Failure, PlanResult, Scene
from service.sim.checker import tool_path_length
from service.sim.shortcut import shortcut_tool_path
from service.sim.world import (IK_ORIENTATION_TOL, IK_POSITION_TOL, MOTION_RESOLUTION, World, bisection_order,
                               interpolate)

DEFAULT_BUDGET_S = 2.0

ALGORITHMS = ("rrtconnect", "rrtstar", "bitstar", "aorrtc")
DEFAULT_RANGE: dict[str, float] = {"rrtconnect": 0.1, "aorrtc": 0.25}
"""Per-algorithm maximum extension (rad, L2) where it differs from OMPL's default (see module docstring)."""

_OMPL_LOG_QUIET = True


def _ompl():
    """Import OMPL lazily (the registry must be importable without it) and quieten its log."""
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou

    global _OMPL_LOG_QUIET
    if _OMPL_LOG_QUIET:
        ou.setLogLevel(ou.LOG_WARN)
        _OMPL_LOG_QUIET = False
    return ob, og, ou


@dataclass(frozen=True)
class OmplOptions:
    resolution: float = MOTION_RESOLUTION
    """Largest per-joint step (rad) between checked configurations of a motion (the checker's 0.01)."""
    goal_fraction: float = 0.25
    """Share of the budget goal sampling may take once at least one goal was found."""
    goal_fraction_max: float = 0.6
    """Share of the budget goal sampling may take while none was found."""
    known_goals_suffice: bool = False
    """The soft deadline (`goal_fraction`) passes with known goals alone (`plan(..., goals=)`, `auto`'s approach
    choice), as until December 25; False: it waits for one goal sampled here, up to `goal_fraction_max`, since the
    known goals can be out of a path's reach (other crops' crops-simple-0034: the choice's 2 goals after 0.11 s, no
    solution). On the tuning splits (December 25, `runs/s22/kg.sh`, not committed: `auto` with either value in one
    command per split and budget, v2 `experience` `--leave-one-out`, the first 100 v2 `train`, the other crops'
    seed-6 twin, 1 s and 2 s: 560 plans per value) those whose sampler searched with fewer than `max_goals` known
    goals alone went from 6 to 1, success unchanged (2 s: 100 / 100 / 100 / 100 % either way; 1 s: train 99 %
    either way, a different scene) and median times within 0.03 s either way, the longest sampling 0.70 s where no
    goal was found beyond the choice's (train-0017, solved). A second 1 s command on `train` with AORRTC
    (`runs/s22/kg1-train`): 98 % with False, 100 % with True, AORRTC 98 %; neither of False's failures waited on
    the rule: train-0017 had no known goals (its choice cut short; True failed it in the first command), and on
    train-0020 both commands' False plans had the choice's 3 goals and found no path among 6 goals, while True's
    choices, cut short, had supplied none."""
    max_goals: int = 8
    """Stop goal sampling once this many distinct valid cutting configurations are found."""
    goal_min_separation: float = 0.1
    """Kept goal configurations differ by at least this (rad, L2)."""
    goal_local_search: bool = True
    """After the grid, half the poses perturb one of the least-blocked poses seen (see sample_cutting_goals)."""
    simplify: bool = True
    simplify_fraction: float = 0.1
    """Share of the budget reserved for simplification when an anytime planner would use it all."""
    end_reserve_s: float = 0.1
    """Search and simplification end this long (at most half the budget) before the deadline: the
    re-verification of the path and the tool path run after them. With the search running to the deadline,
    7 of 300 OMPL plans on v2 test-complex (this 2-core machine, load 2) came back 51-156 ms after it, past
    the harness's budget + 50 ms."""
    stop_on_first: bool = False
    """Stop anytime planners at their first exact solution (tests use it with a generous budget)."""
    improve_s: float = 0.0
    """With `stop_on_first`, AORRTC only: the search goes on improving its first solution for up to this long (s),
    but not past the search's end less `shortcut_s`, so that the tool-path shortcut keeps its time; 0: it stops at
    once. (RRT* reports its solution only when it returns, so it could not stop early.)"""
    range: float | None = None
    """Planner's maximum extension (rad, L2); None = `DEFAULT_RANGE`, else OMPL's 0.2 x the extent."""
    samples_per_batch: int | None = None
    """BIT*'s samples per batch; None = OMPL's default (100)."""
    experience_goals: int = 0
    """Cutting poses drawn from the retrieved experience's pose GMMs of k's cell (`experience_cutting_poses`),
    tried before the grid; 0: goal sampling ignores the experience (the plain baselines)."""
    shortcut_s: float = 0.0
    """After simplification, shorten the tool path (`service.sim.shortcut.shortcut_tool_path`: greedy
    shortcuts, a switch to another configuration of the goal set, partial shortcuts) for at most this long
    (s, within the search's end); 0: off (the plain baselines return OMPL's simplified path)."""
    shortcut_patience: int = 0
    """Partial shortcuts stop after this many failed tries in a row (0: none)."""


def cutting_quaternion(frame, theta: float, psi: float, tilt: float = 0.0) -> np.ndarray:
    """Tool orientation of a cutting pose: approach angle `theta` about v_b1 (0 = from the robot's side), the
    approach tilted by `tilt` (rad) toward v_b1 (|z_tool . v_b1| = |sin tilt|; 0: exactly orthogonal) and roll
    `psi` about the approach axis. -> (4,) [x, y, z, w]."""
    x_t, y_t, z_t = frame.rotation[:, 0], frame.rotation[:, 1], frame.rotation[:, 2]
    flat = -math.cos(theta) * x_t + math.sin(theta) * y_t
    approach = math.cos(tilt) * flat + math.sin(tilt) * z_t
    u0 = -math.sin(tilt) * flat + math.cos(tilt) * z_t  # v_b1 tilted with it: orthogonal to the approach
    w0 = np.cross(approach, u0)
    tool_x = math.cos(psi) * u0 + math.sin(psi) * w0
    tool_y = np.cross(approach, tool_x)
    return matrix_to_quat(np.stack([tool_x, tool_y, approach], axis=1))


@dataclass(frozen=True)
class CuttingPose:
    """A candidate pose of the goal region (`World.goal`): approach `theta`, roll `psi`, `tilt` toward v_b1
    (rad), and the tool origin's `offset` (3,) from k (m, in T_k's axes)."""

    theta: float
    psi: float
    tilt: float = 0.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def tool_pose(self, frame, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (position (3,), quaternion (4,)) in the world frame."""
        return (np.asarray(k, float) + frame.vector_to_world(np.asarray(self.offset)),
                cutting_quaternion(frame, self.theta, self.psi, self.tilt))


def region_limits(goal) -> tuple[float, float]:
    """(largest offset from k in m, largest tilt in rad) of candidate poses inside `goal`: the region shrunk by
    IK's tolerances, so that a solution IK accepts still lies in the region."""
    return goal.delta - IK_POSITION_TOL, math.asin(max(0.0, goal.epsilon - IK_ORIENTATION_TOL))


def cutting_pose_from_local(position: np.ndarray, quaternion: np.ndarray, goal) -> CuttingPose:
    """The pose of the goal region nearest to a tool pose given in T_k ((3,) position, (4,) quaternion relative
    to T_k): its approach angle about v_b1 and roll kept, its tilt toward v_b1 and its offset from k clipped into
    the region (`region_limits`)."""
    r_max, tilt_max = region_limits(goal)
    rot = quat_to_matrix(quaternion)
    approach, tool_x = rot[:, 2], rot[:, 0]
    tilt = float(np.clip(math.asin(float(np.clip(approach[2], -1.0, 1.0))), -tilt_max, tilt_max))
    theta = math.atan2(float(approach[1]), -float(approach[0]))
    flat = np.array([-math.cos(theta), math.sin(theta), 0.0])
    u0 = -math.sin(tilt) * flat + math.cos(tilt) * np.array([0.0, 0.0, 1.0])
    w0 = np.cross(math.cos(tilt) * flat + math.sin(tilt) * np.array([0.0, 0.0, 1.0]), u0)
    psi = math.atan2(float(np.dot(tool_x, w0)), float(np.dot(tool_x, u0)))
    offset = np.asarray(position, float)
    norm = float(np.linalg.norm(offset))
    if norm > r_max:
        offset = offset * (r_max / norm)
    return CuttingPose(theta, psi, tilt, tuple(map(float, offset)))


HINT_CELL_RADIUS = 0.1
"""Farthest risk-cell centre (m from k, T_k) whose pose models may guide the goal set."""


def experience_cutting_poses(experience, n: int, rng: np.random.Generator, goal) -> list[CuttingPose]:
    """n cutting poses guided by an experience (paper §3.3's G_p, G_q): tool poses drawn from the position and
    orientation GMMs of the risk cell that holds k (both in T_k of the experience's source scene, used in the new
    scene's T_k), each moved into the goal region (`cutting_pose_from_local`). Where k's cell has no model
    (exploration found no valid pose there: 25 of the 100 shipped experiences), the risk cell nearest to k
    within HINT_CELL_RADIUS guides instead: its poses are on the way in, so their orientations still say from
    where the approach got through. [] without such a cell."""
    if experience is None or n <= 0 or not experience.cells:
        return []
    cell = experience.cell_of(np.zeros(3)) or min(experience.cells, key=lambda c: float(np.linalg.norm(c.center)))
    if float(np.linalg.norm(cell.center)) - 0.5 * cell.size > HINT_CELL_RADIUS:
        return []
    positions = cell.position_gmm.sample(n, rng)
    quats = cell.orientation_gmm.sample(n, rng)
    return [cutting_pose_from_local(p, q, goal) for p, q in zip(positions, quats)]


def random_cutting_pose(rng: np.random.Generator, goal) -> CuttingPose:
    """A pose drawn from the goal region: approach angle uniform on the circle around v_b1 (no side preferred:
    before December 2026 it was N(0, 0.6 rad) about the robot-facing approach, a bias toward the project's own
    generator; AORRTC solved the same 39 of the first 40 `experience` scenes and 30 of 30 v2 `experience` scenes
    either way), roll uniform, sin(tilt) uniform, offset uniform in the ball (`region_limits`)."""
    r_max, tilt_max = region_limits(goal)
    theta = rng.uniform(-math.pi, math.pi)
    direction = rng.normal(size=3)
    direction /= max(float(np.linalg.norm(direction)), 1e-12)
    offset = direction * r_max * rng.random() ** (1.0 / 3.0)
    return CuttingPose(float(theta), float(rng.uniform(-math.pi, math.pi)),
                       float(math.asin(rng.uniform(-math.sin(tilt_max), math.sin(tilt_max)))),
                       tuple(map(float, offset)))


def perturbed_cutting_pose(rng: np.random.Generator, pose: CuttingPose, goal) -> CuttingPose:
    """A local step from `pose` (LOCAL_SIGMA in approach and roll, LOCAL_TILT_SIGMA, LOCAL_OFFSET_SIGMA), kept
    inside the goal region."""
    r_max, tilt_max = region_limits(goal)
    offset = np.asarray(pose.offset) + rng.normal(0.0, LOCAL_OFFSET_SIGMA, 3)
    norm = float(np.linalg.norm(offset))
    if norm > r_max:
        offset *= r_max / norm
    return CuttingPose(float(np.clip(pose.theta + rng.normal(0.0, LOCAL_SIGMA[0]), -math.pi, math.pi)),
                       float(pose.psi + rng.normal(0.0, LOCAL_SIGMA[1])),
                       float(np.clip(pose.tilt + rng.normal(0.0, LOCAL_TILT_SIGMA), -tilt_max, tilt_max)),
                       tuple(map(float, offset)))


class HandProxy:
    """A parked second copy of the robot in the same PyBullet client, used to reject a candidate tool
    pose before paying for IK: the links rigidly attached to the tool frame (the last arm link, the hand
    and its fingers at their default opening, as in `World`) are put at the pose by moving the copy's
    base, and their contacts with the scene's obstacles are read. If they touch, no IK solution of the
    pose can be collision-free. One per (client, robot), parked 50 m below the world when idle; `World`'s
    queries only look at their own obstacle bodies, so the copy never disturbs them."""

    PARK = (0.0, 0.0, -50.0)

    def __init__(self, client, spec, robot_body: int):
        self.client = client
        self.body = client.loadURDF(spec.urdf, basePosition=self.PARK, useFixedBase=True)
        names, parent = {}, {}
        for j in range(client.getNumJoints(self.body)):
            info = client.getJointInfo(self.body, j)
            names[info[1].decode()] = j
            names[info[12].decode()] = j
            parent[j] = info[16]
        tool = names[spec.tool_link]
        last = names[spec.joint_names[-1]]  # child link of the last arm joint

        def descends(link: int) -> bool:
            while link != -1:
                if link == last:
                    return True
                link = parent[link]
            return False

        self.rigid_links = frozenset(j for j in parent if descends(j))
        # Only the tool-rigid links take part in collision detection, and never with the robot itself:
        # the rest of the copy would add costly mesh-mesh pairs.
        robot = robot_body
        for j in [-1, *parent]:
            if j not in self.rigid_links:
                client.setCollisionFilterGroupMask(self.body, j, 0, 0)
        for j in self.rigid_links:
            for r in range(-1, client.getNumJoints(robot)):
                client.setCollisionFilterPair(self.body, robot, j, r, 0)
        client.resetBasePositionAndOrientation(self.body, [0, 0, 0], [0, 0, 0, 1])
        for name, v in zip(spec.joint_names, spec.rest):
            client.resetJointState(self.body, names[name], float(v))
        st = client.getLinkState(self.body, tool, computeForwardKinematics=True)
        self._tool_inv = client.invertTransform(st[4], st[5])
        self.inner_spheres = _inner_spheres(self)
        # obstacles farther than this (plus the margin) from every queried tool position cannot touch the spheres
        self.inner_reach = float(np.max(np.linalg.norm(self.inner_spheres[:, :3], axis=1) + self.inner_spheres[:, 3],
                                        initial=0.0))
        self.park()

    def park(self) -> None:
        self.client.resetBasePositionAndOrientation(self.body, self.PARK, [0, 0, 0, 1])

    def place(self, position, quaternion) -> None:
        """Put the copy's tool frame at this pose (world frame)."""
        pos, orn = self.client.multiplyTransforms(list(position), list(quaternion), *self._tool_inv)
        self.client.resetBasePositionAndOrientation(self.body, pos, orn)

    def penetration(self, position, quaternion, obstacles: frozenset, margin: float) -> float:
        """How far (m, summed over contact points) the tool-rigid links come inside `margin` of the bodies
        in `obstacles` at this tool pose; 0 when they stay clear."""
        return self.penetrations(position, quaternion, obstacles, (margin,))[0]

    def penetrations(self, position, quaternion, obstacles: frozenset, margins: tuple[float, ...]) -> list[float]:
        """`penetration` for several margins (each below Bullet's 0.02 m contact threshold) from one contact
        pass: a pose's wide and exact queries cost one collision detection instead of two."""
        c = self.client
        self.place(position, quaternion)
        c.performCollisionDetection()
        depths = [0.0] * len(margins)
        for cp in c.getContactPoints(bodyA=self.body):
            if cp[3] in self.rigid_links and cp[2] in obstacles:
                for i, margin in enumerate(margins):
                    if cp[8] <= margin:
                        depths[i] += margin - cp[8] + 1e-9
        return depths

    def surely_touching(self, positions: np.ndarray, rotations: np.ndarray, obstacles: ObstacleArrays,
                        margin: float) -> np.ndarray:
        """(N, 3) tool positions, (N, 3, 3) tool rotations -> (N,) bool: the hand certainly comes within `margin`
        of an obstacle at these poses, because one of its `inner_spheres` does (by SURE_TOL more than needed, for
        Bullet's own tolerance). No simulator call: a pose it flags is one `penetrations` would find touching,
        and in dense clutter it flags most of those at a fraction of the cost (`python -m bench.choice`: of the
        approach choice's candidate poses at k, on 100 v2 `experience` scenes 86 % of those Bullet finds touching
        and on 100 v2 `train` scenes 69 %, none that Bullet finds clear; 6.7 against 36.5 ms and 5.5 against
        20.1 ms per scene, docs/results/choice-v2-*). False where it cannot tell."""
        positions, rotations = np.asarray(positions, float), np.asarray(rotations, float)
        hit = np.zeros(len(positions), bool)
        if not len(positions):
            return hit
        mid = positions.mean(axis=0)
        spread = float(np.max(np.linalg.norm(positions - mid, axis=1)))
        obstacles = obstacles.near(mid, spread + self.inner_reach + margin)
        for c, r in zip(self.inner_spheres[:, :3], self.inner_spheres[:, 3]):
            live = np.flatnonzero(~hit)
            if not len(live):
                break
            centres = positions[live] + rotations[live] @ c
            mid = centres.mean(axis=0)
            reach = float(np.max(np.linalg.norm(centres - mid, axis=1))) + r + margin
            hit[live] = obstacles.near(mid, reach).signed_distance(centres) - r <= margin - SURE_TOL
        return hit

    def touches(self, position, quaternion, obstacles: frozenset, margin: float) -> bool:
        """Do the tool-rigid links come within `margin` of a body in `obstacles` at this tool pose?"""
        return self.penetration(position, quaternion, obstacles, margin) > 0.0


INNER_SPHERES = 16
"""Spheres inside the hand's collision shapes that `HandProxy.surely_touching` tests, the largest cover first. On the
576 candidate poses at k of each of the first 30 v2 `experience` scenes (a one-off loop, `runs/s17/st_time.py`, not
committed), 6 / 8 / 12 / 16 / 24 of them flagged 10,803 / 10,923 / 12,488 / 14,695 / 15,325 poses in 4.0 / 4.7 / 6.2 /
7.2 / 8.9 ms per scene; each pose flagged saves a ~30 us Bullet pass, so 16 cost least in all."""
INNER_SPACING = 0.01
"""Grid spacing (m) of the candidate sphere centres inside each collision hull."""
SURE_TOL = 1e-3
"""How much nearer than the margin (m) an inner sphere must come for `surely_touching` to flag the pose: Bullet
rounds a box's edges and corners by its 1 mm collision margin, so near a corner it measures up to (sqrt(3) - 1) mm
more than the exact distance (`ObstacleArrays.signed_distance`, never more than Bullet's)."""


def _obj_vertices(path: str) -> np.ndarray:
    """The vertices of a Wavefront OBJ file, (V, 3)."""
    with open(path, encoding="utf-8") as f:
        return np.array([[float(x) for x in line.split()[1:4]] for line in f if line.startswith("v ")], float)


def _inner_spheres(proxy: HandProxy) -> np.ndarray:
    """(S, 4) spheres [x, y, z, r] in the tool frame inside the convex hulls that Bullet collides the tool-rigid
    links' meshes as (with a pose-independent margin Bullet only adds to them). Centres on an INNER_SPACING grid,
    radius the distance to the nearest hull facet; INNER_SPHERES of them picked greedily, each covering the most
    grid centres the ones before left uncovered. Links with other shapes than meshes get none (conservative)."""
    from scipy.spatial import ConvexHull

    c = proxy.client
    proxy.place([0, 0, 0], [0, 0, 0, 1])  # the tool frame is the world frame here
    candidates = [np.empty((0, 4))]
    for link in sorted(proxy.rigid_links):
        inertial = c.getLinkState(proxy.body, link, computeForwardKinematics=True)[:2]
        for shape in c.getCollisionShapeData(proxy.body, link):
            if shape[2] != pybullet.GEOM_MESH:
                continue
            frame_pos, frame_orn = c.multiplyTransforms(*inertial, shape[5], shape[6])
            rot = np.array(c.getMatrixFromQuaternion(frame_orn)).reshape(3, 3)
            hull = ConvexHull(_obj_vertices(shape[4].decode()) * np.asarray(shape[3]) @ rot.T + frame_pos)
            lo, hi = hull.points.min(axis=0), hull.points.max(axis=0)
            grid = np.stack(np.meshgrid(*(np.arange(a, b, INNER_SPACING) for a, b in zip(lo, hi)), indexing="ij"),
                            axis=-1).reshape(-1, 3)
            depth = np.min(-(grid @ hull.equations[:, :3].T + hull.equations[:, 3]), axis=1)
            candidates.append(np.c_[grid[depth > 0.0], depth[depth > 0.0]])
    cand = np.vstack(candidates)
    covers = np.linalg.norm(cand[:, None, :3] - cand[None, :, :3], axis=2) <= cand[:, 3:4]
    chosen, uncovered = [], np.ones(len(cand), bool)
    while len(chosen) < INNER_SPHERES and uncovered.any():
        gain = (covers & uncovered).sum(axis=1)
        i = int(np.argmax(gain))
        chosen.append(cand[i])
        uncovered &= ~covers[i]
    return np.array(chosen).reshape(-1, 4)


_hand_proxies: dict[tuple[int, str], HandProxy] = {}


def hand_proxy(world: World) -> HandProxy:
    key = (id(world.client), world.spec.name)
    if key not in _hand_proxies:
        _hand_proxies[key] = HandProxy(world.client, world.spec, world.robot.body)
    return _hand_proxies[key]


@dataclass
class GoalSampling:
    goals: list[np.ndarray]
    poses: int
    """Candidate tool poses drawn."""
    hand_rejected: int
    """Poses whose hand (HandProxy) touched an obstacle: no IK was tried."""
    attempts: int
    """IK calls."""
    ik_failures: int
    rejected_collision: int
    rejected_posture: int
    duplicates: int
    time_s: float
    known: int = 0
    """Configurations known beforehand (`sample_cutting_goals(known=)`) that were kept."""


_THETA_GRID = tuple(sorted({math.radians(d) for d in range(-150, 181, 30)}, key=lambda t: (abs(t), t)))
"""Approach angles of the grid: the whole circle around v_b1 every 30 deg, from the robot's side outward (a
fifth of the verified cutting configurations of the v2 split approach from beyond 90 deg)."""
_PSI_GRID = tuple(i * math.pi / 4 for i in range(-3, 5))
ELITE = 8
"""Blocked poses kept for the local search: those whose hand penetrates the obstacles least."""
ELITE_MISSES = 8
"""Local-search poses in a row that cleared the hand but reached no cutting configuration, after which the kept
blocked poses are dropped and the local search starts again from the poses drawn next. Measured with the sampler
alone at the AORRTC baseline's deadlines (0.5 s soft, 1.2 s hard; December 24 night, `runs/s18/goalfail.py`, not
committed): on v2 `experience`, 3 seeds each, the samplings that found no goal went from 2 to 0 with experience
hints (experience-0035; 0 at 16 as well, 1 at 32 on that scene) and stayed 0 without; on the first 100 v2 `train`
scenes, 2 seeds, from 1 to 0 with hints; median sampling times within 5 ms, the old split's `experience` unchanged."""
LOCAL_SIGMA = (0.08, 0.12)
"""Local search steps (rad) in approach angle and roll around a kept blocked pose."""
LOCAL_TILT_SIGMA = 0.03
"""Local search step (rad) in the approach's tilt toward v_b1."""
LOCAL_OFFSET_SIGMA = 0.004
"""Local search step (m) of the tool origin around k."""


def sample_cutting_goals(world: World, rng: np.random.Generator, soft_deadline: float, hard_deadline: float,
                         opts: OmplOptions, valid, hints: Sequence[CuttingPose] = (),
                         known: Sequence[np.ndarray] = ()) -> GoalSampling:
    """Valid cutting configurations of `world.scene` until `opts.max_goals` are found, `soft_deadline`
    passes with at least one sampled here (or one known, with `opts.known_goals_suffice`), or `hard_deadline` passes
    (perf_counter times).

    Poses are drawn from the World's goal region (`world.goal`, the checker's cutting-pose set): first a
    deterministic grid at its centre (tool at k, approach orthogonal to v_b1: theta every 30 deg, robot side first
    about v_b1, 8 rolls), then `random_cutting_pose` draws over the whole region (approach, roll, tilt toward
    v_b1, offset from k). A pose whose hand touches an obstacle (`HandProxy`, at the World's margin) is dropped
    before IK; otherwise IK is tried from the start configuration, the rest pose and a random configuration
    (after the grid, a goal found earlier replaces the rest pose half of the time), and the first solution
    that is in the goal region (`World.is_cutting_pose`), valid and not within `opts.goal_min_separation` of a
    kept one is kept. With `opts.goal_local_search`, half the poses after the grid perturb one of the ELITE
    least-blocked poses seen; after ELITE_MISSES of those in a row cleared the hand and reached nothing, the kept
    poses are dropped (the search had drifted where the hand fits and the arm does not). `hints` (e.g.
    `experience_cutting_poses`) are tried before the grid. `known` configurations (e.g. those `auto`'s approach
    choice solved) are kept first, each where it is in the goal region, valid and separated from those kept (no hand
    test: they are configurations, not poses)."""
    scene = world.scene
    frame = scene_frame(scene)
    spec = world.spec
    lo, hi = spec.lower_array, spec.upper_array
    start, rest = np.asarray(scene.start_joints, float), np.asarray(spec.rest, float)
    grid = [*hints, *(CuttingPose(t, p) for t in _THETA_GRID for p in _PSI_GRID)]
    proxy = hand_proxy(world)
    obstacles = frozenset(world.obstacle_bodies)
    goals: list[np.ndarray] = []
    elite: list[tuple[float, CuttingPose]] = []  # (penetration, pose) of the least-blocked poses
    misses = 0  # local-search poses in a row that cleared the hand and reached no cutting configuration
    stats = dict(poses=0, hand_rejected=0, attempts=0, ik_failures=0, rejected_collision=0,
                 rejected_posture=0, duplicates=0)
    t0 = time.perf_counter()
    for q in map(np.asarray, known):
        if (len(goals) < opts.max_goals and world.is_cutting_pose(q) and valid(q)
                and all(np.linalg.norm(q - g) >= opts.goal_min_separation for g in goals)):
            goals.append(q)
    n_known = len(goals)
    enough = max(1, n_known if opts.known_goals_suffice else n_known + 1)  # goals that let the soft deadline pass
    try:
        while True:
            now = time.perf_counter()
            if len(goals) >= opts.max_goals or now >= hard_deadline or (len(goals) >= enough and now >= soft_deadline):
                break
            i = stats["poses"]
            stats["poses"] += 1
            parent = None
            if i < len(grid):
                pose = grid[i]
            elif opts.goal_local_search and elite and rng.random() < 0.5:
                parent = elite[int(rng.integers(len(elite)))]
                pose = perturbed_cutting_pose(rng, parent[1], world.goal)
            else:
                pose = random_cutting_pose(rng, world.goal)
            position, quat = pose.tool_pose(frame, scene.k)
            depth = proxy.penetration(position, quat, obstacles, world.margin)
            if depth > 0.0:
                stats["hand_rejected"] += 1
                if len(elite) < ELITE or depth < elite[-1][0]:
                    elite.append((depth, pose))
                    elite.sort(key=lambda e: e[0])
                    del elite[ELITE:]
                continue
            reached = False  # a valid cutting configuration of this pose (kept, or one near a kept one)
            second = goals[int(rng.integers(len(goals)))] if goals and i >= len(grid) and rng.random() < 0.5 \
                else rest
            for seed_q in (start, second, rng.uniform(lo, hi)):
                if time.perf_counter() >= hard_deadline:
                    break
                stats["attempts"] += 1
                sol = world.ik(position, quat, seed=seed_q)
                if not sol.success:
                    stats["ik_failures"] += 1
                    continue
                q = sol.q
                if not world.is_cutting_pose(q):
                    stats["rejected_posture"] += 1
                    continue
                if not valid(q):
                    stats["rejected_collision"] += 1
                    continue
                if any(np.linalg.norm(q - g) < opts.goal_min_separation for g in goals):
                    stats["duplicates"] += 1
                    reached = True
                    continue
                goals.append(q)
                reached = True
                break  # one configuration per pose; move on to another pose
            if parent is not None:
                # a local search can drift among poses the hand clears and no IK reaches (experience-0035: 0 goals in
                # 2,300 poses, 750 IK tries): after ELITE_MISSES such poses in a row it starts afresh
                misses = 0 if reached else misses + 1
                if misses >= ELITE_MISSES:
                    elite.clear()
                    misses = 0
    finally:
        proxy.park()
    return GoalSampling(goals=goals, time_s=time.perf_counter() - t0, known=n_known, **stats)


def _joint_length(path: np.ndarray) -> float:
    """L2 joint-space length (OMPL's path-length objective in this space)."""
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) if len(path) > 1 else 0.0


def _checked_states(path: np.ndarray, resolution: float) -> int:
    """How many configurations `interpolate` checks along a joint path."""
    steps = np.abs(np.diff(path, axis=0)).max(axis=1) / resolution
    return int(np.sum(np.maximum(1, np.ceil(steps - 1e-12))))


def _first_then(pdef, end: float, improve_s: float, improve_end: float):
    """A termination test (`time.perf_counter`): true at `end`, or once the problem has an exact solution, `improve_s`
    after it first had one or at `improve_end`, whichever comes first."""
    found: list[float] = []

    def stop() -> bool:
        now = time.perf_counter()
        if now >= end:
            return True
        if not found:
            if not pdef.hasExactSolution():
                return False
            found.append(now)
        return now >= min(found[0] + improve_s, improve_end)

    return stop


class _Abort(Exception):
    """Raised from the validity callbacks past the deadline; nanobind carries it through OMPL's C++ frames
    back to `solve`/`simplifySolution`, so a planner that never returns (AORRTC's loop, ompl/ompl#1471)
    still does."""


class OmplPlanner:
    """One OMPL algorithm behind the `Planner` protocol. Build via `get_planner("ompl:<algorithm>")`."""

    def __init__(self, algorithm: str, name: str | None = None, **options: Any):
        if algorithm not in ALGORITHMS:
            raise ValueError(f"unknown OMPL algorithm {algorithm!r}; known: {ALGORITHMS}")
        self.algorithm = algorithm
        self.name = name or f"ompl:{algorithm}"
        self.options = replace(OmplOptions(), **options)
        if self.options.resolution > 0.02:
            raise ValueError("motion resolution must be <= 0.02 rad")
        if self.options.improve_s > 0.0 and algorithm != "aorrtc":
            raise ValueError("improve_s is for AORRTC (with stop_on_first) only")

    def _make_planner(self, og, si):
        cls = {"rrtconnect": og.RRTConnect, "rrtstar": og.RRTstar, "bitstar": og.BITstar,
               "aorrtc": og.AORRTC}[self.algorithm]
        planner = cls(si)
        rng = self.options.range if self.options.range is not None else DEFAULT_RANGE.get(self.algorithm)
        if rng is not None and hasattr(planner, "setRange"):
            planner.setRange(float(rng))
        if self.options.samples_per_batch is not None and hasattr(planner, "setSamplesPerBatch"):
            planner.setSamplesPerBatch(int(self.options.samples_per_batch))
        return planner

    def warm_up(self, scene: Scene, context) -> None:
        """Pay the per-process costs (OMPL import, robot and HandProxy loading, the base's index when it uses
        experiences) before a timed plan."""
        _ompl()
        hand_proxy(context.world(scene))
        if self.options.experience_goals:
            context.retrieve(scene)

    @property
    def anytime(self) -> bool:
        return self.algorithm != "rrtconnect"

    def plan(self, scene: Scene, *, budget_s: float = DEFAULT_BUDGET_S, seed: int = 0, context,
             start_path: Sequence[Sequence[float]] | None = None,
             goals: Sequence[Sequence[float]] = ()) -> PlanResult:
        """Plan in `context.world(scene)` (its collision margin and goal region; see the module docstring); with
        `experience_goals`, the result names the experience that guided the goal set.

        `start_path` (m, dof): a valid path from start_joints that did not reach the goal (e.g. the augment agent's
        executed moves). Its configurations are start states too: the search may go on from any of them, and a
        solution rooted at one is returned behind the part of `start_path` that leads there
        (`details["start_path"]`).

        `goals` (k, dof): cutting configurations known beforehand (e.g. `auto`'s approach choice), the first of
        the goal set where they pass its tests (`details["goal_sampling"]["known"]`)."""
        result = self._plan(scene, budget_s, seed, context, start_path, goals)
        if self.options.experience_goals:
            retrieved = context.retrieve(scene)  # retrieved once per context: no second query
            result.experience = retrieved.ref if retrieved is not None else None
        return result

    def _plan(self, scene: Scene, budget_s: float, seed: int, context,
              start_path: Sequence[Sequence[float]] | None, known_goals: Sequence[Sequence[float]]) -> PlanResult:
        t0 = time.perf_counter()
        budget_s = float(budget_s)
        deadline = t0 + budget_s
        ob, og, ou = _ompl()
        opts = self.options
        end = deadline - min(opts.end_reserve_s, 0.5 * budget_s)  # the search's and simplifier's deadline
        timing: dict[str, float] = {}
        details: dict[str, Any] = {"algorithm": self.algorithm, "options": asdict(opts),
                                   "ompl_seed": int(seed) + 1, "simplified": False}
        start = np.asarray(scene.start_joints, float)
        prefix = np.asarray(start_path if start_path is not None else [start], float)
        if not np.allclose(prefix[0], start, atol=1e-9, rtol=0.0):
            raise ValueError("start_path must begin at the scene's start_joints")

        def shared_prefix(qs: np.ndarray) -> int:
            """How many leading waypoints `qs` has in common with `prefix` (0: it does not begin at start)."""
            return next((i for i in range(min(len(prefix), len(qs)), 0, -1)
                         if np.allclose(qs[:i], prefix[:i], atol=1e-9, rtol=0.0)), 0)

        def rooted(qs: np.ndarray) -> np.ndarray:
            """A path from a configuration of `prefix` (where the search started it) behind the prefix up to it."""
            root = next(i for i in range(len(prefix)) if np.allclose(prefix[i], qs[0], atol=1e-9, rtol=0.0))
            return np.concatenate([prefix[:root], qs]) if root else qs

        def fail(failure: Failure, reason: str) -> PlanResult:
            return PlanResult.failed(scene, self.name, failure, reason, planning_time_s=time.perf_counter() - t0,
                                     timing=timing, details=details)

        world = context.world(scene)
        spec = world.spec
        dof = spec.dof
        lo, hi = spec.lower_array, spec.upper_array
        timing["world_s"] = time.perf_counter() - t0

        if world.in_collision(start):
            return fail(Failure.collision, "start configuration in collision")
        details["margin_m"] = world.margin
        counters = {"states": 0, "motions": 0, "motion_states": 0}
        # Past `abort_at[0]` the validity callbacks raise _Abort: at `end` during the search
        # (OMPL's own termination condition comes first; this stops a planner that ignores it, see
        # _Abort), before the verification reserve during simplification.
        abort_at = [end]

        def valid_q(q: np.ndarray) -> bool:
            return bool(np.all(q >= lo) and np.all(q <= hi)) and not world.in_collision(q)

        def motion_valid(q0: np.ndarray, q1: np.ndarray) -> bool:
            """The checker's configurations interpolate(q0, q1)[1:], coarse to fine."""
            qs = interpolate(q0, q1, opts.resolution)
            for k in bisection_order(len(qs) - 1):
                counters["motion_states"] += 1
                if not valid_q(qs[k]):
                    return False
            return True

        if world.is_cutting_pose(start):  # nothing to plan: the one-waypoint path is a success
            details["reason"] = "start is a cutting configuration"
            return PlanResult(scene_id=scene.id, planner=self.name, success=True, failure=None,
                              joint_path=[start.tolist()], tool_path=[world.fk(start).as_list()],
                              path_length_m=0.0, planning_time_s=time.perf_counter() - t0, steps=0,
                              timing=timing, details=details)

        # -- goal set --------------------------------------------------------------------------
        rng = np.random.default_rng(seed)
        hints: list[CuttingPose] = []
        if opts.experience_goals:
            retrieved = context.retrieve(scene)
            hints = experience_cutting_poses(retrieved.experience if retrieved else None, opts.experience_goals,
                                             rng, world.goal)
            details["experience_goal_hints"] = len(hints)
        gs = sample_cutting_goals(world, rng, t0 + opts.goal_fraction * budget_s,
                                  t0 + opts.goal_fraction_max * budget_s, opts, valid_q, hints, known_goals)
        timing["goal_sampling_s"] = gs.time_s
        details["goal_sampling"] = {k: v for k, v in asdict(gs).items() if k != "goals"}
        details["goal_states"] = len(gs.goals)
        if not gs.goals:
            return fail(Failure.invalid_ik, "no valid cutting configuration found within the budget")

        raw_path: np.ndarray | None = None
        if self.algorithm == "aorrtc" or start_path is not None:
            # OMPL 2.0.1's AORRTC returns a zero-length goal-to-goal path, or never returns, when the
            # start connects straight to a goal (ompl/ompl#1420, fix pending in #1471). Do its
            # straight-line check here: the shortest collision-free straight motion to a goal.
            # A start path's end (the nearest to the goal it got) is tried as well, for every algorithm.
            t_direct = time.perf_counter()
            for a, q in sorted(((a, g) for a in {0, len(prefix) - 1} for g in gs.goals),
                               key=lambda c: float(np.linalg.norm(c[1] - prefix[c[0]]))):
                if time.perf_counter() >= end:
                    break
                if motion_valid(prefix[a], q):
                    raw_path = np.concatenate([prefix[:a + 1], q[None]])
                    break
            timing["direct_check_s"] = time.perf_counter() - t_direct
            details["direct_connection"] = raw_path is not None

        if raw_path is None:
            # -- OMPL problem ------------------------------------------------------------------
            space = ob.RealVectorStateSpace(dof)
            bounds = ob.RealVectorBounds(dof)
            for j in range(dof):
                bounds.setLow(j, float(lo[j]))
                bounds.setHigh(j, float(hi[j]))
            space.setBounds(bounds)
            ss = og.SimpleSetup(space)
            si = ss.getSpaceInformation()

            def as_array(s) -> np.ndarray:
                return np.fromiter((s[j] for j in range(dof)), float, dof)

            def state_valid(s) -> bool:
                counters["states"] += 1
                if time.perf_counter() >= abort_at[0]:
                    raise _Abort
                return valid_q(as_array(s))

            class _Motion(ob.MotionValidator):
                """`motion_valid` for OMPL: the end state is checked, the start state not."""

                def checkMotion(self, s1, s2) -> bool:  # noqa: N802 (OMPL's name)
                    counters["motions"] += 1
                    if time.perf_counter() >= abort_at[0]:
                        raise _Abort
                    return motion_valid(as_array(s1), as_array(s2))

            ss.setStateValidityChecker(state_valid)
            motion_validator = _Motion(si)
            si.setMotionValidator(motion_validator)
            s_start = space.allocState()
            for j in range(dof):
                s_start[j] = float(start[j])
            ss.setStartState(s_start)
            for q in prefix[1:]:
                s = space.allocState()
                for j in range(dof):
                    s[j] = float(q[j])
                ss.addStartState(s)
            goal = ob.GoalStates(si)
            for q in gs.goals:
                s = space.allocState()
                for j in range(dof):
                    s[j] = float(q[j])
                goal.addState(s)
            ss.setGoal(goal)

            # Reseed OMPL right before the planner and its samplers are allocated.
            ou.setLogLevel(ou.LOG_NONE)  # setSeed complains (harmlessly) once any RNG exists
            ou.RNG.setSeed(int(seed) + 1)
            ou.setLogLevel(ou.LOG_WARN)
            if opts.stop_on_first and opts.improve_s <= 0.0:
                # Anytime planners stop once the objective is satisfied; any cost satisfies this one.
                objective = ob.PathLengthOptimizationObjective(si)
                objective.setCostThreshold(ob.Cost(math.inf))
                ss.setOptimizationObjective(objective)
            planner = self._make_planner(og, si)
            ss.setPlanner(planner)
            ss.setup()
            if hasattr(planner, "getRange"):
                details["range_rad"] = float(planner.getRange())

            # -- search ------------------------------------------------------------------------
            reserve = opts.simplify_fraction * budget_s if (opts.simplify and self.anytime) else 0.0
            solve_s = end - time.perf_counter() - reserve
            if solve_s <= 0.0:
                return fail(Failure.timeout, "budget spent before the search could start")
            if opts.stop_on_first and opts.improve_s > 0.0:
                search_end = time.perf_counter() + solve_s
                ptc = ob.PlannerTerminationCondition(_first_then(ss.getProblemDefinition(), search_end, opts.improve_s,
                                                                 search_end - opts.shortcut_s))
            else:
                ptc = ob.timedPlannerTerminationCondition(float(solve_s))
                if opts.stop_on_first:  # AORRTC ignores the threshold; RRT* reports only at its end
                    ptc = ob.plannerOrTerminationCondition(
                        ptc, ob.exactSolnPlannerTerminationCondition(ss.getProblemDefinition()))
            t_solve = time.perf_counter()
            try:
                status_name = ss.solve(ptc).asString()
            except _Abort:
                # A planner that ignored its termination condition; a solution it had already
                # reported to the problem definition is still used.
                details["aborted"] = True
                status_name = "aborted"
            timing["solve_s"] = time.perf_counter() - t_solve
            details["ompl_status"] = status_name
            if not ss.haveExactSolutionPath():
                details["counters"] = dict(counters)
                if ss.haveSolutionPath():
                    return fail(Failure.no_solution, f"only an approximate solution ({status_name})")
                return fail(Failure.timeout, f"no solution within the budget ({status_name})")
            path = ss.getSolutionPath()
            raw_path = rooted(np.array([as_array(path.getState(i)) for i in range(path.getStateCount())]))
            details["cost_raw_rad"] = _joint_length(raw_path)
        else:
            ss = None
        details["waypoints_raw"] = len(raw_path)

        def verified(qs: np.ndarray) -> bool:
            """Starts at start, ends in a cutting pose, every segment free at the checker's
            configurations (with the margin, no cut-off); the segments it shares with `start_path` were checked
            by whoever made it."""
            shared = shared_prefix(qs)
            return (len(qs) >= 2 and shared >= 1 and world.is_cutting_pose(qs[-1])
                    and all(motion_valid(q0, q1) for q0, q1 in zip(qs[shared - 1:-1], qs[shared:])))

        # -- simplification --------------------------------------------------------------------
        # ss.simplifySolution in the remaining budget less the time re-verification will take
        # (estimated from this run's cost per checked configuration), stopped by _Abort. An
        # interrupted simplifier may leave a modified path behind (checkAndRepair samples into it), so
        # candidates are re-verified, shortest (joint space, OMPL's objective) first, and the first
        # that passes is returned; the raw path is always a candidate.
        per_state = timing.get("solve_s", 0.0) / max(1, counters["motion_states"] + counters["states"])
        verify_est = per_state * _checked_states(raw_path, opts.resolution)
        candidates = [("raw", raw_path)]
        if opts.simplify and ss is not None:
            remaining = end - verify_est - time.perf_counter()
            if remaining > 0.01:
                abort_at[0] = end - verify_est
                t_simp = time.perf_counter()
                try:
                    ss.simplifySolution(float(remaining))
                except _Abort:
                    details["simplify_interrupted"] = True
                timing["simplify_s"] = time.perf_counter() - t_simp
                path = ss.getSolutionPath()
                simplified = rooted(np.array([as_array(path.getState(i)) for i in range(path.getStateCount())]))
                if not np.array_equal(simplified, raw_path):
                    candidates.append(("simplified", simplified))
            else:
                details["simplify_skipped"] = "no budget left"
        t_ver = time.perf_counter()
        chosen = next(((tag, qs) for tag, qs in sorted(candidates, key=lambda c: _joint_length(c[1]))
                       if verified(qs)), None)
        timing["verify_s"] = time.perf_counter() - t_ver
        details["counters"] = dict(counters)
        if chosen is None:
            if details.get("aborted"):  # the aborted planner's partial solution is not to be trusted
                return fail(Failure.timeout, "aborted; its reported solution failed re-verification")
            return fail(Failure.collision, "the planner's path failed re-verification")
        if start_path is not None:
            details["start_path"] = {"configurations": len(prefix), "used": shared_prefix(chosen[1])}
        details["simplified"] = chosen[0] == "simplified"
        if len(candidates) > 1 and not details["simplified"]:
            details["simplify_rejected"] = "simplified path failed re-verification; raw path kept"
        details["cost_rad"] = _joint_length(chosen[1])
        joint_path = chosen[1].copy()
        joint_path[0] = start  # OMPL copies the start exactly; make it explicit
        if opts.shortcut_s > 0.0:
            # Every new segment is checked at the World's margin; the goal set's configurations are valid and
            # straight segments between configurations within the joint limits stay within them.
            left = max(0.0, min(opts.shortcut_s, end - time.perf_counter()))
            short = shortcut_tool_path(world, joint_path, time.monotonic() + left, goals=gs.goals,
                                       rng=np.random.default_rng(seed), patience=opts.shortcut_patience)
            joint_path = short.joint_path
            timing["shortcut_s"] = short.seconds
            details["shortcut"] = {"raw_path_length_m": short.raw_length_m, "path_length_m": short.length_m,
                                   "tried": short.tried, "accepted": short.accepted}
        details["waypoints"] = len(joint_path)
        planning_time = time.perf_counter() - t0

        # -- result ----------------------------------------------------------------------------
        t_post = time.perf_counter()
        tool_path = [world.fk(q).as_list() for q in joint_path]
        length = tool_path_length(world, joint_path)
        timing["postprocess_s"] = time.perf_counter() - t_post
        return PlanResult(scene_id=scene.id, planner=self.name, success=True, failure=None,
                          joint_path=joint_path.tolist(), tool_path=tool_path, path_length_m=length,
                          planning_time_s=planning_time, steps=len(joint_path) - 1, timing=timing,
                          details=details)


def rrtconnect(**options: Any) -> OmplPlanner:
    return OmplPlanner("rrtconnect", **options)


def rrtstar(**options: Any) -> OmplPlanner:
    return OmplPlanner("rrtstar", **options)


def bitstar(**options: Any) -> OmplPlanner:
    return OmplPlanner("bitstar", **options)


def aorrtc(**options: Any) -> OmplPlanner:
    return OmplPlanner("aorrtc", **options)


EXPERIENCE_GOALS = 16
"""Experience-guided cutting poses tried first by `ompl:aorrtc+experience` and `auto`'s sampler stage."""


def aorrtc_experience(**options: Any) -> OmplPlanner:
    """AORRTC whose goal set starts with cutting poses drawn from the retrieved experience (issue: the
    experience-guided sampler)."""
    return OmplPlanner("aorrtc", name="ompl:aorrtc+experience", **{"experience_goals": EXPERIENCE_GOALS, **options})
