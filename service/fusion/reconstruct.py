"""Real-time policy reconstruction (paper §3.1.4, §3.4, Algorithm 2): one step of the augment agent.

All actions are 7-D and in the target frame T_k of the scene being planned (method decisions §1, §6):
``a = (dp, q)`` with ``dp`` (3,) a displacement in step units (the tool moves ``LAMBDA * dp`` metres, each
component in [-1, 1]) and ``q`` (4,) a scalar-last target orientation reached by SLERP with ``GAMMA`` per step.
A retrieved experience stores its risk cells and GMMs in *its* source scene's T_k and is applied in the new
scene's T_k unchanged (that is what makes an experience transfer).

One step (`reconstruct_action`):

1. Find the risk cell of the experience that contains the current tool position (in T_k). Outside every
   risk cell the action is the policy's a_theta (``Outcome.outside``; the paper's "pi* reduces to pi_theta").
2. Inside one, per round: a_theta from the actor (round 0: the original agent's own choice, i.e. the
   deterministic action, or a sample right after a rejected move or in a restart; later rounds: a seeded sample from the
   actor's Gaussian, the paper's "SampleFrom pi_theta"), and a_E = (p_G - p_t, q_G) with (p_G, q_G) sampled from
   that cell's position and orientation GMMs (`experience_action`).
3. Both are virtually executed from the current configuration and scored with the training environment's
   reward (`service.agent.env.transition_reward`, the same function `PickEnv.step` uses; a rejected
   move leaves the arm in place and costs -100 as in training).
4. Fusion (`fuse`): p_mix = (w_theta p_theta + w_E p_E) / (w_theta + w_E) (Eq. 19-20) and
   q_mix = SLERP(q_theta, q_E, gamma = w_E / (w_theta + w_E)).
5. Rejection (`rejection_loop`): a_mix is accepted only if its move has an IK solution, is collision-free and
   its reward beats both parents'. Otherwise the round counts as a rejection and new a_theta, a_E are drawn.
   After `epsilon` rejections the better parent is returned (see below).

Decisions where the paper is ambiguous (method decisions §3-§5), each one a constant or argument here:

- **Positive weights** (§3). The rewards are penalties (negative), so Eq. 19-21 cannot use them directly.
  ``(w_theta, w_E) = softmax((r_theta, r_E) / tau)`` (`positive_weights`): positive, summing to 1, monotone
  (the better-scored action always gets the larger weight) and invariant to a constant added to both
  rewards. ``tau`` is in reward units: a valid move's reward differs from another's by ~0.01-1, a rejected
  move costs -100, so with the default TAU = 0.25 a rejected parent gets weight ~e^-400 -> the mix is its
  valid partner. Weights are clipped into [W_FLOOR, 1 - W_FLOOR] so they stay strictly positive.
- **SLERP parameter** (§4). Algorithm 2 line 7 has gamma = w_E / (w_theta + w_E), Eq. 21 has
  w_theta / (w_theta + w_E). We use Algorithm 2's: SLERP(q_theta, q_E, t) is q_theta at t = 0 and q_E at t = 1,
  so *more weight on a_E moves q_mix toward q_E*, consistently with how p_mix weights p_E. SLERP takes the
  shorter arc (q_E is flipped when q_theta . q_E < 0; `service.scene.geometry.slerp`).
- **Experience action units** (§6). a_E's position part is p_G - p_t in metres; in action units that is
  (p_G - p_t) / LAMBDA, scaled down uniformly (direction kept) so that its largest component is 1: the tool
  moves to p_G if it is within one step, else one step toward it. q_E = q_G is a target orientation like q_theta.
- **Rejection loop result** (§5). After `epsilon` rejections we return the best *valid* parent among every
  parent evaluated in this step (a superset of the paper's last pair: they are all already executed), by
  reward; if no parent was valid we return the best-scored one with ``Outcome.no_valid`` and the rollout
  rejects that move as it rejects any invalid move. A parent whose move reaches the cutting pose ends the
  loop at once (``Outcome.goal``): only another success could beat it. When the step's time runs out
  (``max_step_s``, the step's share of the time left (``pace``) or the plan's deadline) the loop stops early
  with the best parent (``Outcome.deadline``); one round always runs.
- **a_theta after a refused a_theta.** Resamples come from the same observation (the paper's rule). Telling the
  policy that its virtual move was refused (collision flag raised, as the environment would after a rejected
  move) is available as `FusionParams.tell_policy` and is off: it did not help (below).
- The actor's reward function is imported, not re-derived: every candidate is scored exactly as the
  environment scores the same move during training.

Tuning (only on the `experience` split: 100 complex scenes, each planned with the most similar experience of
the *other* 99 (leave-one-out), 2 s budget, seed 0, checker-judged successes out of 100):

    actor of episode 2000 (original agent 50):
        TAU 0.1 / 0.25 / 1.0  (EPSILON 4):    80 / 78 / 75
        EPSILON 2 / 4 / 8     (TAU 0.25):     73 / 78 / 79
        tell_policy on / off:                 70 / 77
    actor of episode 2800 of the old split, now models/actor-v1.pt (original agent 57):
        tell_policy on / off:                 80 / 84
    policy_first (keep a valid a_theta): 24 vs 26 of the first 40 scenes (episode-1200 actor), not adopted

Differences of 2-3 plans are within run-to-run noise (wall-clock caps); the defaults TAU = 0.25 and
EPSILON = 4 sit on the plateau, and EPSILON 8 costs more time per step for no gain.
"""
from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from service.agent.env import transition_reward
from service.agent.rollout import explores
from service.agent.observation import (COLLISION, GAMMA, LAMBDA, action_quat_local, action_to_world,
                                       canonical_quat)
from service.experience.experience import Experience, RiskCell
from service.scene.frames import TargetFrame
from service.scene.geometry import slerp
from service.sim.world import Execution, World

TAU = 0.25
"""Softmax temperature of the fusion weights, in reward units (module docstring; tuned on `experience`)."""
EPSILON = 4
"""Rejections after which the better parent is returned (Algorithm 2's threshold epsilon)."""
MAX_STEP_S = 0.25
"""Wall-clock cap (s) of one step's rejection loop; the plan's deadline caps it too."""
PACE = 1.5
"""Time sharing of the rejection loop: a step may spend at most (time left) / (PACE * d / LAMBDA + 2), i.e. the
time left shared over the steps still expected (d: distance to k; the path is ~PACE x the straight line).
0 disables it (then only MAX_STEP_S and the deadline cap a step)."""
W_FLOOR = 1e-9
"""Fusion weights are clipped into [W_FLOOR, 1 - W_FLOOR] (strictly positive even when exp underflows)."""


class Source(str, enum.Enum):
    """Which generated a step's action (the contract's `source` of /v1/step)."""

    policy = "policy"
    experience = "experience"
    fusion = "fusion"


class Outcome(str, enum.Enum):
    """How a step's action was decided."""

    outside = "outside"
    """The tool is outside every risk cell (or there is no usable experience): a_theta, no reconstruction."""
    fused = "fused"
    """a_mix was accepted (valid and better than both parents)."""
    better_parent = "better_parent"
    """epsilon rejections: the best valid parent was returned."""
    goal = "goal"
    """A parent's move reaches the cutting pose; returned at once."""
    deadline = "deadline"
    """The step's time ran out before epsilon rejections; the best parent so far was returned."""
    no_valid = "no_valid"
    """No parent (and no mix) was valid: the best-scored parent is returned, and the move will be rejected."""
    policy_valid = "policy_valid"
    """`FusionParams.policy_first`: the policy's own move is valid and kept."""


@dataclass(frozen=True)
class FusionParams:
    """The constants of one reconstruction step (module docstring)."""

    tau: float = TAU
    epsilon: int = EPSILON
    max_step_s: float = MAX_STEP_S
    pace: float = PACE
    stop_on_goal: bool = True
    tell_policy: bool = False
    """After a_theta's virtual execution is rejected, later rounds draw a_theta from the observation the
    environment would give after that rejected move (same state, collision flag 1), as the original agent's
    next step would. Off by default: the paper resamples from the unchanged observation, and on the
    `experience` split (100 scenes, leave-one-out) telling the policy did not help (80 vs 84 successes)."""
    theta_mean_after_refusal: bool = True
    """The first a_theta drawn after such a refusal is the actor's deterministic action (later ones samples)."""
    policy_first: bool = False
    """Keep round 0's a_theta whenever its move is valid (reconstruct only where the policy's own move is
    rejected). Not the paper's rule; an ablation (see `bench/ablations.py`)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau) and self.tau > 0):
            raise ValueError(f"tau: must be finite and > 0, got {self.tau}")
        if int(self.epsilon) < 0:
            raise ValueError(f"epsilon: must be >= 0, got {self.epsilon}")
        if not self.max_step_s > 0:
            raise ValueError(f"max_step_s: must be > 0, got {self.max_step_s}")
        if not self.pace >= 0:
            raise ValueError(f"pace: must be >= 0, got {self.pace}")


@dataclass(frozen=True)
class Candidate:
    """An action with its virtual execution from the current configuration and its reward."""

    action: np.ndarray
    """(7,) in T_k."""
    source: Source
    execution: Execution
    reward: float
    success: bool = False
    """The move is valid and ends in the cutting pose."""

    @property
    def valid(self) -> bool:
        return self.execution.valid


@dataclass
class Reconstruction:
    """The result of one step; `to_decision` makes the `StepDecision` the rollout consumes."""

    action: np.ndarray
    """(7,) chosen action in T_k."""
    source: Source
    outcome: Outcome
    rejections: int
    """Rounds whose a_mix was rejected."""
    execution: Execution | None = None
    """The chosen action's virtual execution from the current configuration (None: not executed yet)."""
    reward: float | None = None
    in_risk_cell: bool = False
    cell: tuple[int, int, int] | None = None
    """Index of the risk cell the tool was in."""
    rounds: int = 0
    """a_theta / a_E pairs evaluated."""
    info: dict[str, Any] = field(default_factory=dict)

    def to_decision(self):
        from service.agent.rollout import StepDecision

        info = {"outcome": self.outcome.value, "rounds": self.rounds, **self.info}
        if self.cell is not None:
            info["cell"] = list(self.cell)
        if self.reward is not None:
            info["reward"] = float(self.reward)
        return StepDecision(np.asarray(self.action, np.float32), self.source.value, int(self.rejections),
                            self.execution, bool(self.in_risk_cell), info)


# --- pure pieces ------------------------------------------------------------------------------------------

def positive_weights(r_theta: float, r_E: float, tau: float = TAU) -> tuple[float, float]:
    """Fusion weights from two (negative) rewards: softmax((r_theta, r_E) / tau).

    scalars -> (w_theta, w_E), both in [W_FLOOR, 1 - W_FLOOR], w_theta + w_E = 1 (up to the floor),
    w_E increasing in r_E and decreasing in r_theta, equal weights for equal rewards.
    """
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau: must be finite and > 0, got {tau}")
    r_theta, r_E = float(r_theta), float(r_E)
    if not (math.isfinite(r_theta) and math.isfinite(r_E)):
        raise ValueError(f"rewards must be finite, got {r_theta}, {r_E}")
    # w_E = 1 / (1 + exp((r_theta - r_E) / tau)), written without overflow.
    z = (r_theta - r_E) / tau
    w_E = math.exp(-z) / (1.0 + math.exp(-z)) if z >= 0 else 1.0 / (1.0 + math.exp(z))
    w_E = min(max(w_E, W_FLOOR), 1.0 - W_FLOOR)
    return 1.0 - w_E, w_E


def slerp_parameter(w_theta: float, w_E: float) -> float:
    """gamma = w_E / (w_theta + w_E) (Algorithm 2 line 7): 0 keeps q_theta, 1 gives q_E."""
    s = float(w_theta) + float(w_E)
    if not s > 0:
        raise ValueError("weights must have a positive sum")
    return float(w_E) / s


def fuse(a_theta: np.ndarray, a_E: np.ndarray, w_theta: float, w_E: float,
         hold: np.ndarray | None = None) -> np.ndarray:
    """a_mix of two 7-D actions in T_k. (7,), (7,), scalars -> (7,) float64.

    p_mix = (w_theta p_theta + w_E p_E) / (w_theta + w_E) (Eq. 19-20); q_mix = SLERP(q_theta, q_E,
    w_E / (w_theta + w_E)) on the shorter arc, returned with w >= 0. A degenerate quaternion part is replaced as
    `action_to_world` would (by `hold`, the current tool orientation in T_k, else the nominal cutting one).
    """
    a_theta, a_E = np.asarray(a_theta, float), np.asarray(a_E, float)
    if a_theta.shape != (7,) or a_E.shape != (7,):
        raise ValueError(f"actions must have shape (7,), got {a_theta.shape} and {a_E.shape}")
    if not (w_theta > 0 and w_E > 0):
        raise ValueError(f"weights must be positive, got {w_theta}, {w_E}")
    gamma = slerp_parameter(w_theta, w_E)
    p = (1.0 - gamma) * a_theta[:3] + gamma * a_E[:3]
    q = slerp(action_quat_local(a_theta, hold), action_quat_local(a_E, hold), gamma)
    return np.concatenate([p, canonical_quat(q)])


def experience_action(cell: RiskCell, p_local: np.ndarray, rng: np.random.Generator,
                      lam: float = LAMBDA) -> np.ndarray:
    """a_E = (p_G - p_t, q_G) in action units, (p_G, q_G) drawn from `cell`'s GMMs. -> (7,) float64.

    p_local (3,) is the tool position p_t in T_k (metres); the displacement p_G - p_t is divided by `lam` and, if
    its largest component exceeds 1, scaled down uniformly (its direction is kept: one step toward p_G).
    q_G is the sampled orientation relative to T_k, with w >= 0. Draws exactly one position and one orientation
    from `rng`.
    """
    p_G = cell.position_gmm.sample(1, rng)[0]
    q_G = cell.orientation_gmm.sample(1, rng)[0]
    dp = (np.asarray(p_G, float) - np.asarray(p_local, float)) / lam
    m = float(np.max(np.abs(dp)))
    if m > 1.0:
        dp = dp / m
    return np.concatenate([dp, canonical_quat(q_G)])


def evaluate_action(world: World, frame: TargetFrame, q: np.ndarray, action: np.ndarray, source: Source,
                    hold: np.ndarray | None = None) -> Candidate:
    """Virtually execute a 7-D T_k action from q exactly as the rollout would, and score it."""
    dp, q_target = action_to_world(frame, action, hold)
    ex = world.execute(q, dp, q_target, LAMBDA, GAMMA)
    r, success, _ = transition_reward(world, q, ex)
    return Candidate(np.asarray(action, float), source, ex, r, success)


# --- the rejection loop -------------------------------------------------------------------------------------

def _best_parent(parents: list[Candidate]) -> Candidate:
    """Best valid parent by reward; if none is valid, the best-scored one (first wins ties)."""
    valid = [c for c in parents if c.valid]
    pool = valid or parents
    return max(pool, key=lambda c: c.reward)


def rejection_loop(sample_theta: Callable[[int], np.ndarray], sample_experience: Callable[[int], np.ndarray],
                   evaluate: Callable[[np.ndarray, Source], Candidate], params: FusionParams = FusionParams(),
                   deadline: float | None = None, clock: Callable[[], float] = time.monotonic,
                   hold: np.ndarray | None = None) -> Reconstruction:
    """Algorithm 2 lines 1-24 for one step, independent of the simulator.

    sample_theta(i) / sample_experience(i): the i-th round's a_theta / a_E (7,); evaluate(action, source) ->
    Candidate (virtual execution and reward). Runs rounds until a mix is accepted, `params.epsilon` rejections,
    a parent reaches the goal, or the time is up (deadline / params.max_step_s from the call, whichever first);
    at least one round always runs. Returns a Reconstruction with in_risk_cell=True.
    """
    start = clock()
    stop_at = start + params.max_step_s
    if deadline is not None:
        stop_at = min(stop_at, deadline)
    parents: list[Candidate] = []
    rejections = 0
    rounds = 0
    mix_valid = 0
    outcome = Outcome.better_parent
    while True:
        a_theta = np.asarray(sample_theta(rounds), float)
        c_theta = evaluate(a_theta, Source.policy)
        if params.stop_on_goal and c_theta.success:  # a_E is not even drawn: nothing needs to beat this
            return _result(c_theta, Outcome.goal, rejections, rounds + 1, mix_valid)
        if params.policy_first and rounds == 0 and c_theta.valid:
            return _result(c_theta, Outcome.policy_valid, rejections, 1, mix_valid)
        a_E = np.asarray(sample_experience(rounds), float)
        c_E = evaluate(a_E, Source.experience)
        rounds += 1
        parents += [c_theta, c_E]
        if params.stop_on_goal and c_E.success:
            return _result(c_E, Outcome.goal, rejections, rounds, mix_valid)
        w_theta, w_E = positive_weights(c_theta.reward, c_E.reward, params.tau)
        a_mix = fuse(a_theta, a_E, w_theta, w_E, hold)
        c_mix = evaluate(a_mix, Source.fusion)
        mix_valid += int(c_mix.valid)
        if c_mix.valid and c_mix.reward > max(c_theta.reward, c_E.reward):
            return _result(c_mix, Outcome.fused, rejections, rounds, mix_valid,
                           {"w_E": round(w_E, 6)})
        rejections += 1
        if rejections >= params.epsilon:
            outcome = Outcome.better_parent
            break
        if clock() >= stop_at:
            outcome = Outcome.deadline
            break
    best = _best_parent(parents)
    if not best.valid:
        outcome = Outcome.no_valid
    return _result(best, outcome, rejections, rounds, mix_valid)


def _result(c: Candidate, outcome: Outcome, rejections: int, rounds: int, mix_valid: int,
            info: dict | None = None) -> Reconstruction:
    return Reconstruction(action=c.action, source=c.source, outcome=outcome, rejections=rejections,
                          execution=c.execution, reward=c.reward, in_risk_cell=True, rounds=rounds,
                          info={"mix_valid": mix_valid, **(info or {})})


# --- one step against a world --------------------------------------------------------------------------------

def reconstruct_action(ctx, policy, experience: Experience | None, params: FusionParams = FusionParams(),
                       theta0: np.ndarray | None = None) -> Reconstruction:
    """One step of the augment agent from `ctx` (a `service.agent.rollout.StepContext`).

    policy: an `ActorPolicy` (`act(obs, deterministic, rng)`); experience: the retrieved Experience (None: the
    policy alone). theta0: round 0's a_theta if already computed (else the original agent's choice: the
    deterministic action, or a sample right after a rejected move). All randomness comes from ctx.rng.
    Outside every risk cell the action is a_theta and is not executed here (`execution` None).
    """
    t0 = time.perf_counter()
    explore = explores(ctx)
    # After a rejected virtual a_theta: 0 none yet; 1 rejected, flagged draw not made yet; 2 flagged draws made.
    refused = [0]

    def sample_theta(i: int) -> np.ndarray:
        if i == 0 and theta0 is not None:
            return np.asarray(theta0, float)
        t = time.perf_counter()
        obs, deterministic = ctx.obs, (i == 0 and not explore)
        if refused[0] and params.tell_policy:
            # What the environment shows after that rejected move: the same state with the collision flag raised.
            obs = np.array(ctx.obs, copy=True)
            obs[COLLISION] = 1.0
            deterministic = refused[0] == 1 and params.theta_mean_after_refusal and ctx.obs[COLLISION] < 0.5
            refused[0] = 2
        a = policy.act(obs, deterministic=deterministic, rng=ctx.rng)
        ctx.timing["policy"] = ctx.timing.get("policy", 0.0) + time.perf_counter() - t
        return np.asarray(a, float)

    pose = ctx.world.fk(ctx.q)
    p_local = ctx.frame.point_to_local(pose.position)
    cell = experience.cell_of(p_local) if experience is not None else None
    if cell is None:
        a = sample_theta(0)
        ctx.timing["fusion"] = ctx.timing.get("fusion", 0.0) + time.perf_counter() - t0
        return Reconstruction(a, Source.policy, Outcome.outside, 0)
    hold = canonical_quat(ctx.frame.quat_to_local(pose.quaternion))

    def sample_experience(i: int) -> np.ndarray:
        return experience_action(cell, p_local, ctx.rng)

    def evaluate(action: np.ndarray, source: Source) -> Candidate:
        c = evaluate_action(ctx.world, ctx.frame, ctx.q, action, source, hold)
        if source is Source.policy and not c.valid and refused[0] == 0:
            refused[0] = 1
        return c

    deadline = ctx.deadline
    if params.pace > 0 and math.isfinite(deadline):
        d = float(np.linalg.norm(p_local))
        left = deadline - time.monotonic()
        deadline = min(deadline, time.monotonic() + left / (params.pace * d / LAMBDA + 2.0))
    rec = rejection_loop(sample_theta, sample_experience, evaluate, params, deadline=deadline, hold=hold)
    rec.cell = tuple(int(i) for i in cell.index)
    ctx.timing["fusion"] = ctx.timing.get("fusion", 0.0) + time.perf_counter() - t0
    return rec
