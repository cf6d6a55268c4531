"""Scripted policy: the environment's sanity check (method decisions §2b) and the demonstrator whose
episodes seed SAC's replay buffer, with an approach chosen per scene (method decisions §2c).

Two parts:

1. `choose_approach(world)`: once per scene, before the first step, pick the cutting approach from what the
   scene says at run time (obstacles, k, v_b1, the start configuration; never a generator's stored
   solution). Candidates are the goal region's poses at k (`service.baselines.ompl_planners.CuttingPose`):
   approach angles `THETAS` about v_b1 (0 = from the robot's side, i.e. z_tool = -x of T_k), tilts
   `TILTS` toward v_b1 (inside the region's epsilon) and `N_ROLLS` rolls about the approach axis.
   - clearance (cheap, no IK): the hand (`HandProxy`: the tool-rigid links at a tool pose) must be clear of
     every obstacle, at the world's margin, at the cutting pose and at `STRAIGHT_IN` points back along the
     approach up to the pre-cut point (the straight-in motion); what it still touches within
     `CLEAR_MARGIN` is the candidate's clearance penalty. Poses whose hand surely touches an obstacle at the
     cutting pose are dropped first without the simulator (`HandProxy.surely_touching`: spheres inside the hand
     against the scene's primitives): Bullet's contact pass would drop them there, and in dense clutter they are
     most of the candidates.
   - reachability: in order of `cost` (clearance penalty, |theta|), IK of the cutting and the pre-cut pose
     seeded at the start (then the rest pose), both configurations inside the joint limits and collision-free,
     the cutting one in the goal region; the joint segment pre-cut -> cut collision-free.
   - transit: for the reachable ones, the poses the policy will command from the start to the pre-cut point
     (LAMBDA-limited steps, SLERP GAMMA, exactly the rule of part 2 without IK) are checked with the hand;
     what it touches there is added to the cost, with the joint distance start -> pre-cut (the smallest move).
   - dry runs: the cheapest reachable candidates (then the fixed approach) are run virtually with the step
     rule of part 2 in the planning world, move by move as the policy will run (`World.execute`), up to
     MAX_DRY_RUNS of them; the first that ends in the cutting pose wins, else the one that ended nearest to k.
     With no candidate reachable the fixed approach is taken without a dry run. The winning dry run's moves
     are kept (`Choice.dry_path`, `Choice.reached`): where they reached the cutting pose they are a plan
     (`auto` uses it).
     This is virtual execution in the scene the planner is given, as fusion's rejection sampling does, so
     it is run-time information; the generator's stored witness is never read.
   - aim points: the goal region holds the tool anywhere within delta of k, and in dense clutter the hand often
     cannot come in onto k itself while it can stop 1 cm short of it or beside it (AORRTC's cutting
     configurations on v2 `experience` lie a median ~1 cm from k). While no dry run has reached, the candidates
     are built again around each aim point of `AIMS` (k moved by AIM_FRACTION * delta along T_k's axes, toward
     the robot first), with fewer IK tries (AIM_IK) and dry runs (AIM_DRY_RUNS) each; the chosen approach keeps
     its aim (`Approach.aim`), and a policy observes the scene from it (`aim_frame`: T_k moved to the aim point,
     the same axes, so actions mean the same; the 20-D observation's distance d stays the distance to k).
   - the choice keeps the approaches it did not take (`Choice.alternatives`, best first): the RL planners'
     restarts go in along them.
2. `scripted_action(obs, approach)`: the step rule, a function of the 20-D observation and the chosen
   approach only (so that the actor, which sees the observation, can imitate it where the approach is
   implied by what it sees; see docs/agent-v2.md for where it is not):
   - orientation: before the tool is aligned with the approach, target the chosen roll; once aligned, of the
     N_ROLLS rolls about the approach axis the one nearest to the current orientation (the smallest turn).
     `Approach.psi = None` (the fixed approach) always takes the nearest roll. SLERP (GAMMA per step)
     turns the tool gradually, by at most `max_turn` per step (the target is moved toward the current
     orientation when SLERP would turn further).
   - after a rejected move (the observation's flag): back off BACKOFF * LAMBDA along the approach (away
     from k) and head for the roll SWITCH candidates further on. Memoryless but sticky: one step turns the
     tool past the midpoint, so the nearest-roll rule keeps the new roll. (Obstacles are not in the
     observation, so trying another roll is all a policy over it can do once a move was refused.)
   - position: first to the pre-cut point `pre_cut` m from k back along the approach, then straight in onto
     k, so the hand comes in along its own axis instead of sweeping through the peduncle and the main
     branch. The final approach starts once the tool is inside a cone around the approach axis (lateral
     offset <= CONE * distance + CONE_R) and aligned within ALIGN of it. Nearer to k than the pre-cut point
     but not yet in the cone or aligned, the tool holds its distance (plus its lateral offset, within
     [HOLD_MIN, pre_cut]) and turns, rather than backing out to the pre-cut point (`waypoint`).
   - step: the displacement to the current waypoint divided by LAMBDA, scaled down uniformly (not clipped per
     axis) so that its largest component is 1.
   - the target quaternion's sign: that of the current orientation's hemisphere (`align_signs`), not w >= 0.
     Both signs are the same rotation and SLERP takes the shorter arc, so the moves do not depend on it; the
     labels a clone learns from do: with w >= 0 the label flips to its negative wherever the target's w crosses
     0 while the observed orientation moves continuously, and a clone of both sides outputs their average, a
     short quaternion pointing nowhere (on the demonstrator's own runs, 7 % of the labels on v2 `train` scenes
     and 13 % on v2 `experience` scenes lay in the other hemisphere; along the rollouts on `experience` of
     models/actor-v2-hold.pt, trained with w >= 0, its target lay a median 21 deg (90th percentile 64 deg) from
     the label where the label's |w| < 0.1, 13-20 deg (29-37 deg) elsewhere). models/actor.pt is trained with
     this rule (models/MODEL_CARD.md).

`Approach()` (theta 0, no tilt, nearest roll) is the fixed -x approach the v1 actor (models/actor-v1.pt) was
trained with (models/MODEL_CARD-v1.md); `--fixed` of the command line below measures it. The rule of that run
differed in two details: no turn limit, and "aligned" tested only the angle to v_b1 (within 22.5 deg of orthogonal), not
the angle to the approach axis (docs/agent-v2.md compares both on the same scenes).

    python -m service.agent.scripted --scenes data/scenes-v2/train --subset 100 [--fixed]
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from service.agent.observation import (ACT_DIM, COLLISION, GAMMA, LAMBDA, OBS_DIM, POS, POS_SCALE, QUAT,
                                       canonical_quat, tool_pos_local)
from service.scene.features import ObstacleArrays
from service.scene.frames import TargetFrame, scene_frame
from service.baselines.ompl_planners import cutting_quaternion, hand_proxy
from service.scene.geometry import align_signs, quat_angle, quat_multiply, quat_to_matrix, slerp, z_axis
from service.scene.models import Failure, PlanResult

PRE_CUT = 0.08
"""Distance (m) of the pre-cut point from k, back along the approach."""
CONE = 0.35
"""Slope of the approach cone (lateral offset allowed per metre along the approach)."""
CONE_R = 0.008
"""Lateral offset (m) allowed at the tip of the cone."""
ALIGN = math.radians(22.5)
"""Angle between z_tool and the approach axis below which the final approach may start."""
HOLD_MIN = 0.04
"""Nearest distance (m) from the aim point along the approach at which the tool turns into alignment
(`waypoint`); nearer, it backs out to here first."""

MAX_TURN = math.radians(10.0)
"""Largest turn of the tool per step (rad): the action's target orientation is moved toward the current one
when SLERP(GAMMA) would turn further. A whole turn at once (up to ~50 deg per step from the start) swings the
wrist through a large joint step whose segment collides or leaves the joint limits, and the refusals repeat
until the plan gives up; ~15 steps of 10 deg fit the ~10-17 steps of the transit."""
N_ROLLS = 8
"""Cutting orientations considered per approach: rolls about z_tool every 360 / N_ROLLS deg."""
SWITCH = 2
"""After a rejected move, head for the roll SWITCH candidates further on (90 deg): one SLERP step turns the
tool ~27 deg, past the midpoint to the next candidate, so the nearest-candidate rule then keeps the new roll."""
BACKOFF = 0.5
"""After a rejected move, also step this fraction of LAMBDA back along the approach (away from k)."""

THETAS = tuple(math.radians(t) for t in sorted(range(-165, 181, 15), key=abs))
"""Approach angles (rad) about v_b1 that `choose_approach` considers; 0 faces the robot."""
TILTS = (0.0, 0.07, -0.07)
"""Tilts (rad) of the approach toward v_b1: |sin 0.07| = 0.07 keeps half the goal region's epsilon (0.15)
as slack for the last step's orientation error."""
STRAIGHT_IN = (0.0, 0.02, 0.04, 0.06)
"""Distances (m) back from k along the approach where the hand must be clear, besides the pre-cut point."""
CLEAR_MARGIN = 0.015
"""Distance (m) within which obstacles near the hand count against a candidate (below Bullet's 0.02 m
contact threshold, so the contact pass reports them)."""
MAX_IK = 48
"""Candidates whose IK is tried, cheapest first (each costs a few ms)."""
MAX_REACHABLE = 12
"""Reachable candidates compared by transit before one is picked."""
THETA_COST = 0.3
"""Cost per rad of |theta|: the robot-facing approach is the shortest and best-conditioned move."""
JOINT_COST = 0.1
"""Cost per rad of the joint distance (L2) from the start to the pre-cut configuration: the smaller move."""
CLEAR_COST = 20.0
"""Cost per metre of hand penetration within CLEAR_MARGIN (straight-in and transit)."""
MAX_DRY_RUNS = 8
"""Reachable candidates (cheapest first, then the fixed approach) run virtually until one reaches the cutting
pose; with none, the one that ended nearest to k."""
DRY_STEPS = 50
"""Step limit of a dry run: the training episode length, so that a chosen approach also fits an episode."""
TRANSIT_STEPS = 40
"""Commanded poses simulated from the start to the pre-cut point (the step limit is 100, training 50)."""

AIM_FRACTION = 0.5
"""Distance of the other aim points from k, as a fraction of the goal region's delta (1 cm of the contract's 2 cm:
the rest is slack for the last step)."""
AIMS = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0),
        (0.0, 0.0, -1.0))
"""Directions (in T_k, toward the robot first) of the aim points whose candidates `choose_approach` checks in turn,
k itself first, while no dry run has reached the cutting pose (`Approach.aim`). Measured on the tuning splits with
and without them in one command (docs/history.md, "Restarts and aim points as measured on December 21")."""
AIM_COST = 10.0
"""Cost per metre of an aim point's distance from k."""
AIM_IK = 12
"""Candidates whose IK is tried per aim point after the first (k itself has MAX_IK)."""
AIM_DRY_RUNS = 2
"""Dry runs per aim point after the first (k itself has MAX_DRY_RUNS)."""

_LOCAL = TargetFrame(np.zeros(3), np.eye(3))
"""T_k itself as a frame, so that `cutting_quaternion` returns orientations in T_k."""


@lru_cache(maxsize=4096)
def _local_roll(theta: float, psi: float, tilt: float) -> np.ndarray:
    """`cutting_quaternion` in T_k, canonical, read-only: every scene's choice builds the same candidates' rolls
    (through SciPy, 15 ms a choice before they were kept)."""
    q = canonical_quat(cutting_quaternion(_LOCAL, theta, psi, tilt))
    q.setflags(write=False)
    return q


@dataclass(frozen=True)
class Approach:
    """A cutting approach in T_k: angle `theta` about v_b1, `tilt` toward it, preferred roll `psi` (None: the
    roll nearest to the current orientation) and the pre-cut distance."""

    theta: float = 0.0
    tilt: float = 0.0
    psi: float | None = None
    pre_cut: float = PRE_CUT
    max_turn: float = MAX_TURN
    aim: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The point the approach heads for, as an offset from k in T_k's axes (m): the goal region holds the tool
    anywhere within delta of k, and where the hand cannot come in onto k itself it may still cut from a point
    short of or beside it (`AIMS`). Policies observe the scene in `aim_frame(T_k, aim)`."""

    @cached_property
    def rolls(self) -> tuple[np.ndarray, ...]:
        """N_ROLLS cutting orientations in T_k about this approach, the preferred roll first."""
        psi0 = 0.0 if self.psi is None else self.psi
        return tuple(_local_roll(self.theta, psi0 + 2 * math.pi * i / N_ROLLS, self.tilt) for i in range(N_ROLLS))

    @cached_property
    def direction(self) -> np.ndarray:
        """Unit vector in T_k's axes from the aim point (k itself where `aim` is zero) toward the pre-cut point
        (-z_tool of every roll)."""
        return -z_axis(self.rolls[0])


def aim_frame(frame: TargetFrame, aim: tuple[float, float, float] | Approach) -> TargetFrame:
    """`frame` (T_k) moved to an aim point (an offset in its axes, or an Approach's `aim`); same axes."""
    offset = np.asarray(aim.aim if isinstance(aim, Approach) else aim, float)
    return frame if not offset.any() else TargetFrame(frame.origin + frame.rotation @ offset, frame.rotation)


def nearest_roll(q_local: np.ndarray, approach: Approach) -> int:
    """Index of the approach's cutting orientation nearest to q_local (T_k, scalar-last)."""
    return int(np.argmax([abs(float(np.dot(c, q_local))) for c in approach.rolls]))


def waypoint(p: np.ndarray, aligned: bool, approach: Approach) -> np.ndarray:
    """Where to head from tool position p (in the observation's frame, whose origin is the aim point): the aim point
    itself once inside the approach cone and aligned, else a point on the approach axis, `along + lateral` from the
    aim point (the tool's distance along the axis plus its distance from it), within [HOLD_MIN, pre_cut]: the
    pre-cut point from afar or wide of the axis, but near the axis the tool holds its distance and turns instead
    of backing out to the pre-cut point. The target then moves continuously with the tool, so that a clone of the
    rule is not torn between going in and backing out where the tool is near the axis but not yet aligned (the
    actor stalled there, its action the average of both: v2 `experience`, December 24)."""
    along = float(p @ approach.direction)
    lateral = float(np.linalg.norm(p - along * approach.direction))
    if aligned and along > -0.005 and lateral <= CONE * max(along, 0.0) + CONE_R:
        return np.zeros(3)
    return float(np.clip(along + lateral, HOLD_MIN, approach.pre_cut)) * approach.direction


def scripted_action(obs: np.ndarray, approach: Approach = Approach()) -> np.ndarray:
    """(20,) observation -> (7,) action in T_k, float32."""
    obs = np.asarray(obs, float)
    p = tool_pos_local(obs)
    q_local = obs[QUAT]
    aligned = float(np.dot(z_axis(q_local), -approach.direction)) >= math.cos(ALIGN)
    step = (waypoint(p, aligned, approach) - p) / LAMBDA
    m = float(np.max(np.abs(step)))
    if m > 1.0:
        step = step / m
    i = nearest_roll(q_local, approach) if aligned or approach.psi is None else 0
    if obs[COLLISION] > 0.5:  # the previous move was rejected: back off and change the roll
        i = (nearest_roll(q_local, approach) + SWITCH) % N_ROLLS
        step = BACKOFF * approach.direction
    target = approach.rolls[i]
    turn = GAMMA * quat_angle(q_local, target)
    if turn > approach.max_turn:
        # an intermediate target, so that this step's SLERP turns the tool by max_turn only
        target = slerp(q_local, target, approach.max_turn / turn)
    a = np.empty(ACT_DIM, dtype=np.float32)
    a[:3] = step
    a[3:] = align_signs(target, q_local)
    return a


# -- choosing the approach ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Choice:
    """What `choose_approach` picked and what it looked at."""

    approach: Approach
    poses: int
    """Candidate cutting poses checked with the hand."""
    clear: int
    """Of those, with the hand clear along the straight-in motion."""
    ik_tried: int
    reachable: int
    dry_runs: int
    """Candidates run virtually (cheapest first, until one reached the cutting pose)."""
    cost: float
    time_s: float
    truncated: bool = False
    """The deadline passed before the choice was complete, or stopped a dry run (its rollout does not begin a step
    that would end past it): `approach` is the best found by then (the nearest dry
    run, else the cheapest reachable candidate, else the fixed approach), not what an unhurried choice would
    pick."""
    dry_path: np.ndarray | None = field(default=None, compare=False)
    """(m, dof) joint path of the chosen approach's dry run: the step rule's executed moves from start_joints,
    each checked as a plan's moves are (None: no dry run was made)."""
    reached: bool = False
    """That dry run ended in the cutting pose: `dry_path` is a plan of the demonstrator."""
    cutting_configurations: tuple[np.ndarray, ...] = field(default=(), compare=False)
    """(dof,) configurations of the reachable candidates' cutting poses: valid, in the goal region, with a free
    straight-in segment from their pre-cut configuration (`auto`'s sampler starts its goal set with them)."""
    alternatives: tuple[Approach, ...] = field(default=(), compare=False)
    """The other approaches the choice would take, best first: the reachable candidates no dry run tried (by
    cost), then those whose dry run failed (nearest to k first; the fixed approach among them if it was tried),
    then the fixed approach if it was not. Empty when nothing was reachable. The RL planners' restarts go in along
    them (`service.agent.rollout`)."""

    @property
    def fallback(self) -> bool:
        """The fixed robot-side approach was taken (nothing reachable, or nothing better in the dry runs)."""
        return math.isnan(self.cost)


def _obs_at(p_local: np.ndarray, q_local: np.ndarray) -> np.ndarray:
    """The parts of an observation `scripted_action` reads (position, quaternion, no rejection)."""
    obs = np.zeros(OBS_DIM, np.float32)
    obs[POS] = np.clip(p_local / POS_SCALE, -1.0, 1.0)
    obs[QUAT] = canonical_quat(q_local)
    return obs


def _transit_penetration(world, frame, approach: Approach, proxy, obstacles) -> float:
    """Hand penetration within CLEAR_MARGIN summed over the poses the step rule commands from the start until
    the tool is at the pre-cut point (IK and the arm's own links are left to the policy's refusals)."""
    pose = world.fk(np.asarray(world.scene.start_joints, float))
    p = frame.point_to_local(pose.position)
    q = canonical_quat(frame.quat_to_local(pose.quaternion))
    total = 0.0
    with world.robot_parked():
        for _ in range(TRANSIT_STEPS):
            if float(np.linalg.norm(p)) <= approach.pre_cut + 0.005:
                break
            a = scripted_action(_obs_at(p, q), approach)
            p = p + LAMBDA * np.clip(a[:3], -1.0, 1.0)
            q = slerp(q, a[3:], GAMMA)
            total += proxy.penetration(frame.point_to_world(p), frame.quat_to_world(q), obstacles, CLEAR_MARGIN)
    return total


def _rounds(candidates: list[tuple]) -> list[tuple]:
    """(cost, Approach, ...) tuples ordered by their rank within their approach angle, then by cost."""
    seen: dict[float, int] = {}
    ranked = []
    for c in sorted(candidates, key=lambda c: c[0]):
        r = seen.get(c[1].theta, 0)
        seen[c[1].theta] = r + 1
        ranked.append((r, c))
    return [c for _, c in sorted(ranked, key=lambda rc: (rc[0], rc[1][0]))]


def _dry_run(world, frame, approach: Approach, max_steps: int, budget_s: float = math.inf) -> tuple[float, PlanResult]:
    """Run the step rule with `approach` virtually in `world` (what the policy will do, move by move) ->
    (the tool's final distance from k, 0 when it ended in the cutting pose; the rollout's plan)."""
    from service.agent.rollout import PolicyRollout, StepDecision

    rollout = PolicyRollout(lambda ctx: StepDecision(scripted_action(ctx.obs, approach)), "dry-run", max_steps)
    plan = rollout.run(world.scene, world, budget_s=budget_s, frame=frame)
    d = 0.0 if plan.success else float(np.linalg.norm(np.asarray(plan.tool_path[-1][:3]) - world.scene.k))
    return d, plan


@lru_cache(maxsize=8)
def _candidates(thetas: tuple[float, ...], tilts: tuple[float, ...]) -> tuple[list[tuple[float, float, float]],
                                                                             np.ndarray]:
    """The candidate cutting poses' (theta, tilt, psi) and their orientations in T_k ((N, 4)), theta-major: they
    do not depend on the scene, which only turns them into the world by T_k's rotation."""
    params = [(theta, tilt, 2 * math.pi * i / N_ROLLS) for theta in thetas for tilt in tilts for i in range(N_ROLLS)]
    return params, np.array([cutting_quaternion(_LOCAL, theta, psi, tilt) for theta, tilt, psi in params])


def _scored_candidates(world, frame: TargetFrame, aim: tuple[float, float, float], thetas, tilts, pre_cut: float,
                       max_ik: int, late, proxy, obstacles, arrays: ObstacleArrays
                       ) -> tuple[list[tuple[float, Approach]], list[np.ndarray], int, int, int]:
    """Part 1's clearance, reachability and transit for the candidates aimed at `frame`'s origin (`aim` from k)
    -> (reachable candidates as (cost, Approach), cheapest first; their cutting configurations; poses checked;
    poses clear; IK tried)."""
    k = np.asarray(frame.origin, float)
    start, rest = np.asarray(world.scene.start_joints, float), np.asarray(world.spec.rest, float)
    poses, clear = 0, []
    params, local = _candidates(tuple(thetas), tuple(tilts))
    quats = quat_multiply(frame.quaternion, local)
    rotations = quat_to_matrix(quats)
    backs = -rotations[:, :, 2]
    aim_cost = AIM_COST * float(np.linalg.norm(aim))
    # most poses of dense clutter put the hand into an obstacle at k: flag those that surely do without Bullet (the
    # same poses are rejected, ~5x cheaper; the other straight-in points see far fewer poses), and run Bullet's
    # contact pass on the rest as before
    touching = proxy.surely_touching(np.broadcast_to(k, backs.shape), rotations, arrays, world.margin)
    with world.robot_parked():
        for (theta, tilt, psi), quat, back, surely in zip(params, quats, backs, touching):
            if late():
                break
            poses += 1
            if surely:
                continue
            penalty = 0.0
            for s in (*STRAIGHT_IN, pre_cut):
                near, inside = proxy.penetrations(k + s * back, quat, obstacles, (CLEAR_MARGIN, world.margin))
                if inside > 0.0:
                    break
                penalty += near
            else:
                cost = THETA_COST * (abs(theta) + abs(tilt)) + CLEAR_COST * penalty + aim_cost
                clear.append((cost, Approach(theta, tilt, psi, pre_cut, aim=aim), quat, back))
    # IK in rounds over the approach angles (each angle's cheapest pose, then its second, ...): a blocked
    # arm rules out an angle's every roll at once, so trying one angle's rolls first would waste the budget
    reachable, cuts, ik_tried = [], [], 0
    for cost, approach, quat, back in _rounds(clear)[:max_ik]:
        if len(reachable) >= MAX_REACHABLE or late():
            break
        ik_tried += 1
        for seed in (start, rest):
            pre = world.ik(k + pre_cut * back, quat, seed=seed)
            if not pre.success or world.in_collision(pre.q):
                continue
            cut = world.ik(k, quat, seed=pre.q)
            if (cut.success and world.is_cutting_pose(cut.q) and not world.in_collision(cut.q)
                    and world.motion_free(pre.q, cut.q)):
                reachable.append((cost + JOINT_COST * float(np.linalg.norm(pre.q - start)), approach))
                cuts.append(cut.q)
                break
    scored = sorted(((cost + CLEAR_COST * _transit_penetration(world, frame, a, proxy, obstacles), a)
                     for cost, a in reachable), key=lambda c: c[0])
    return scored, cuts, poses, len(clear), ik_tried


def warm_up(world) -> None:
    """Build what every approach choice of this process shares, before a timed plan: the hand proxy of `world`'s
    simulator client and the candidate orientations (the first choice of a process pays for them otherwise)."""
    hand_proxy(world)
    _candidates(THETAS, TILTS)


def choose_approach(world, frame: TargetFrame | None = None, thetas=THETAS, tilts=TILTS,
                    pre_cut: float = PRE_CUT, max_dry_runs: int = MAX_DRY_RUNS, dry_steps: int = DRY_STEPS,
                    deadline: float | None = None, aims=AIMS) -> Choice:
    """The approach of `world`'s scene (module docstring, part 1). Deterministic: no randomness is drawn.

    `deadline` (a `time.monotonic()` value): where it passes, the choice stops with what it has
    (`Choice.truncated`), so that a plan's budget holds on a slow or loaded machine."""
    t0 = time.perf_counter()

    def late() -> bool:
        return deadline is not None and time.monotonic() >= deadline

    frame = frame or scene_frame(world.scene)
    proxy = hand_proxy(world)
    obstacles = frozenset(world.obstacle_bodies)
    arrays = ObstacleArrays.of_scene(world.scene)
    poses = clear = ik_tried = dry_runs = 0
    cuts: list[np.ndarray] = []
    candidates: list[tuple[float, Approach]] = []
    tried: dict[Approach, float] = {}
    best, cut_short = None, False
    fixed = Approach(pre_cut=pre_cut)
    for n, direction in enumerate(aims):
        if late() or (best is not None and best[3].success):
            break
        aim = tuple(AIM_FRACTION * world.goal.delta * float(x) for x in direction)
        aimed = aim_frame(frame, aim)  # every approach of this pass aims here, the fixed one (at k) included
        try:
            scored, found, *counts = _scored_candidates(world, aimed, aim, thetas, tilts, pre_cut,
                                                        MAX_IK if n == 0 else AIM_IK, late, proxy, obstacles,
                                                        arrays)
        finally:
            proxy.park()
        poses, clear, ik_tried = poses + counts[0], clear + counts[1], ik_tried + counts[2]
        cuts += found
        candidates += scored
        if n == 0:
            scored.append((math.nan, fixed))
        # With nothing reachable at k the fixed approach is not dry-run (at any aim point, it is taken untried):
        # it is one of the candidates (theta 0, no tilt), and its dry run reached the cutting pose on none of the
        # 26 scenes without a reachable candidate among the first 100 of v2 `experience` and of v2 `train` (tuning
        # splits), at a median 0.24 s of 0.71 s (docs/auto-tuning.md, December 18 night)
        for cost, approach in scored[:max_dry_runs if n == 0 else AIM_DRY_RUNS] if len(scored) > 1 or n else ():
            if late():
                break
            dry_runs += 1
            d, plan = _dry_run(world, aimed, approach, dry_steps,
                               math.inf if deadline is None else max(0.0, deadline - time.monotonic()))
            tried[approach] = d
            if best is None or d < best[0]:
                best = (d, cost, approach, plan)
            if plan.success:
                break
            if plan.failure is Failure.timeout:  # the rollout stopped before its slowest step would pass the deadline
                cut_short = True
                break
        if cut_short:
            break
    # a dry run that reached is what an unhurried choice would also have taken, however late it ended
    truncated = cut_short or (late() and not (best is not None and best[3].success))
    # no dry run made (nothing reachable, or a deadline before the first): the cheapest candidate, which the
    # first dry run would have tried
    _, cost, approach, plan = best if best is not None else (math.inf, *(candidates or [(math.nan, fixed)])[0], None)
    order = dict.fromkeys([a for _, a in sorted(candidates, key=lambda c: c[0]) if a not in tried]
                          + sorted(tried, key=tried.__getitem__) + [fixed])
    alternatives = [a for a in order if a != approach] if candidates else []
    return Choice(approach, poses, clear, ik_tried, len(candidates), dry_runs, float(cost),
                  time.perf_counter() - t0, truncated,
                  None if plan is None else np.asarray(plan.joint_path, float), bool(plan and plan.success),
                  tuple(cuts), tuple(alternatives))


# -- as a planner's chooser, and the sanity check -------------------------------------------------------------

class DemonstratorChooser:
    """A `service.agent.rollout` chooser running the scripted policy: the approach is chosen at the plan's first
    step (`choose_approach`, or the fixed `Approach()` when `choose` is False; kept in `choice`), its time
    reported as the chooser's. The step rule reads the observation in the approach's aim frame."""

    def __init__(self, choose: bool = True):
        self.choose = choose
        self.choice: Choice | None = None

    @property
    def approach(self) -> Approach:
        return self.choice.approach if self.choice else Approach()

    def __call__(self, ctx):
        from service.agent.observation import observe
        from service.agent.rollout import StepDecision

        t = time.perf_counter()
        if ctx.step == 0:
            self.choice = choose_approach(ctx.world, ctx.frame) if self.choose else None
        obs = ctx.obs
        if any(self.approach.aim):
            obs = observe(ctx.world, ctx.q, bool(ctx.obs[COLLISION] > 0.5), aim_frame(ctx.frame, self.approach))
        action = scripted_action(obs, self.approach)
        ctx.timing["policy"] = ctx.timing.get("policy", 0.0) + time.perf_counter() - t
        return StepDecision(action, "policy")


def main(argv: list[str] | None = None) -> int:
    """Plan every scene of a directory (or a seeded subset) with the scripted policy and judge it with the
    contract checker; prints one line per scene and the success rate."""
    import json
    import random
    from pathlib import Path

    from service.agent.rollout import MAX_STEPS, PolicyRollout
    from service.scene.models import load_scene
    from service.sim.checker import check_plan
    from service.sim.world import PLANNING

    ap = argparse.ArgumentParser(prog="python -m service.agent.scripted", description=main.__doc__)
    ap.add_argument("--scenes", required=True, help="scene directory (never a test split when tuning)")
    ap.add_argument("--subset", type=int, default=0, help="seeded subset of this many scenes (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fixed", action="store_true", help="the fixed robot-side approach instead of choosing")
    ap.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ap.add_argument("--budget", type=float, default=60.0, help="seconds per plan (generous: a bound, not a race)")
    ap.add_argument("--out", default=None, help="JSON lines file of the per-scene results")
    a = ap.parse_args(argv)
    files = sorted(str(p) for p in Path(a.scenes).glob("*.json"))
    if a.subset:
        files = sorted(random.Random(f"{a.seed}:{a.scenes}").sample(files, min(a.subset, len(files))))
    rows = []
    for path in files:
        scene = load_scene(path)
        chooser = DemonstratorChooser(not a.fixed)
        with PLANNING.build(scene) as world:
            plan = PolicyRollout(chooser, "scripted", a.max_steps).run(scene, world, a.budget, seed=a.seed)
        check = check_plan(scene, plan.joint_path)
        rows.append({"scene_id": scene.id, "success": check.success, "planner_success": plan.success,
                     "failure": plan.failure.value if plan.failure else None,
                     "check": check.failure.value if check.failure else None,
                     "final_m": None if check.final_distance_m is None else round(check.final_distance_m, 4),
                     "steps": plan.steps, "time_s": round(plan.planning_time_s, 3),
                     "theta_deg": round(math.degrees(chooser.approach.theta)), "tilt": chooser.approach.tilt,
                     "fallback": bool(chooser.choice and chooser.choice.fallback),
                     "choose_s": round(chooser.choice.time_s, 3) if chooser.choice else 0.0})
        print(json.dumps(rows[-1]), flush=True)
    if a.out:
        Path(a.out).write_text("".join(json.dumps(r) + "\n" for r in rows))
    ok = sum(r["success"] for r in rows)
    print(f"success {ok}/{len(files)} = {100 * ok / max(1, len(files)):.1f}% "
          f"({'fixed -x approach' if a.fixed else 'chosen approach'}, {a.max_steps} steps, {a.scenes})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
