"""Shortening a valid joint path for the tool path the checker measures (`tool_path_length`).

Three passes, each keeping the path valid (every new segment is checked as the checker checks motions: no joint
moves more than 0.01 rad between checked configurations, at the World's margin) and its endpoints where they
must be (start_joints; a cutting configuration):

1. **greedy** (`greedy`): from waypoint i, a straight segment to the last waypoint, then halfway back toward i,
   halving until one is free and shortens the tool path; then on from the waypoint reached. What the augment
   agent does to its rollout (a few ms: its waypoints are the executed moves).
2. **goal switching** (`goals`): a straight segment from a waypoint to another valid cutting configuration,
   when that ends the tool path shorter (a sampler's path ends at whichever goal its tree reached first).
3. **partial shortcuts** (`patience` > 0): two random points on the path (anywhere along its segments, not only
   at waypoints; uniform in joint-space arc length) joined straight when that shortens the tool path, until
   `patience` tries in a row fail, `max_draws` pairs have been drawn or the deadline passes. The points cut
   segments into pieces the checker samples afresh, so those pieces are checked too.

A candidate is priced before it is checked: the straight-line distance between its tool positions bounds its
tool length from below, then its tool length is measured, and only a candidate that would shorten the path is
checked for collision (`World.motion_free`, coarse to fine, so a blocked segment is usually rejected after a few
checks). Tool positions come from the batched FK of `service.sim.kinematics`, which makes measuring a segment
about twenty times cheaper than checking it (PyBullet's one-at-a-time FK had made measuring the larger part of
the time). Deterministic for a given `rng` until the deadline binds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from service.scene.models import PlanResult
from service.sim.checker import tool_path_length
from service.sim.kinematics import tool_chain
from service.sim.world import MOTION_RESOLUTION, World, interpolate

EPS_M = 1e-4
"""A change shorter than this (m of tool path) is not an improvement."""


@dataclass
class ShortcutResult:
    joint_path: np.ndarray
    """(m, dof) the shortened path (the input when nothing was found)."""
    length_m: float
    """Its tool path length (the checker's measure)."""
    raw_length_m: float
    tried: dict[str, int] = field(default_factory=dict)
    """Candidates priced per pass (greedy, goal, partial)."""
    draws: int = 0
    """Pairs of points the partial shortcuts drew (`max_draws`)."""
    accepted: dict[str, int] = field(default_factory=dict)
    """Candidates taken per pass."""
    seconds: float = 0.0


class _Path:
    """A joint path with its per-segment tool lengths, kept in step under edits."""

    def __init__(self, world: World, joint_path: Sequence[Sequence[float]]):
        self.world = world
        self.chain = tool_chain(world.spec)
        self.q = [np.asarray(q, float) for q in joint_path]
        samples = [interpolate(a, b, MOTION_RESOLUTION) for a, b in zip(self.q[:-1], self.q[1:])]
        if samples:  # all segments' samples through the FK at once
            steps = np.linalg.norm(np.diff(self.chain.positions(np.concatenate(samples)), axis=0), axis=1)
            ends = np.cumsum([len(x) for x in samples])
            self.seg = [float(np.sum(steps[a:b - 1])) for a, b in zip(np.concatenate([[0], ends[:-1]]), ends)]
        else:
            self.seg = []

    def length(self, q0: np.ndarray, q1: np.ndarray) -> float:
        """Tool path length (m) of the straight joint segment, sampled as the checker samples it."""
        return self.chain.path_length(interpolate(q0, q1, MOTION_RESOLUTION))

    def chord(self, q0: np.ndarray, q1: np.ndarray) -> float:
        """Distance between the tool positions: a lower bound of `length`."""
        a, b = self.chain.positions(np.stack([q0, q1]))
        return float(np.linalg.norm(b - a))

    @property
    def total(self) -> float:
        return float(sum(self.seg))


def greedy(p: _Path, deadline: float, tried: dict[str, int], accepted: dict[str, int]) -> None:
    """Pass 1 (module docstring), in place."""
    q, seg = p.q, p.seg
    n = len(q)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    out, out_seg, i = [q[0]], [], 0
    while i < n - 1:
        nxt, gap, new = i + 1, n - 1 - i, seg[i]
        while gap > 1 and time.monotonic() < deadline:
            j = i + gap
            tried["greedy"] += 1
            old = cum[j] - cum[i]
            if p.chord(q[i], q[j]) < old - EPS_M:
                length = p.length(q[i], q[j])
                if length < old - EPS_M and p.world.motion_free(q[i], q[j]):
                    nxt, new = j, length
                    accepted["greedy"] += 1
                    break
            gap //= 2
        out.append(q[nxt])
        out_seg.append(new if nxt > i + 1 else seg[i])
        i = nxt
    p.q, p.seg = out, out_seg


def switch_goal(p: _Path, goals: Sequence[np.ndarray], deadline: float, tried: dict[str, int],
                accepted: dict[str, int]) -> None:
    """Pass 2 (module docstring), in place: the best-priced switch that is free, candidates cheapest bound first."""
    end = p.q[-1]
    others = [np.asarray(g, float) for g in goals if np.linalg.norm(np.asarray(g, float) - end) > 1e-9]
    if not others or time.monotonic() >= deadline:
        return
    cum = np.concatenate([[0.0], np.cumsum(p.seg)])
    total = cum[-1]
    # bound[i, g]: the path's length up to waypoint i plus the chord from it to goal g (all pairs in one batch).
    here, there = p.chain.positions(np.stack(p.q[:-1])), p.chain.positions(np.stack(others))
    bound = cum[:-1, None] + np.linalg.norm(here[:, None, :] - there[None, :, :], axis=2)
    for flat in np.argsort(bound, axis=None):
        i, gi = np.unravel_index(flat, bound.shape)
        if bound[i, gi] >= total - EPS_M or time.monotonic() >= deadline:
            return
        tried["goal"] += 1
        length = p.length(p.q[i], others[gi])
        if cum[i] + length < total - EPS_M and p.world.motion_free(p.q[i], others[gi]):
            p.q = [*p.q[:i + 1], others[gi]]
            p.seg = [*p.seg[:i], length]
            accepted["goal"] += 1
            return


def partial_shortcuts(p: _Path, rng: np.random.Generator, patience: int, deadline: float,
                      tried: dict[str, int], accepted: dict[str, int], max_draws: int | None = None) -> int:
    """Pass 3 (module docstring), in place -> the pairs drawn."""
    fails = draws = 0
    while (fails < patience and (max_draws is None or draws < max_draws) and time.monotonic() < deadline
           and len(p.q) >= 2):
        draws += 1
        joint = np.array([np.linalg.norm(b - a) for a, b in zip(p.q[:-1], p.q[1:])])
        cum = np.concatenate([[0.0], np.cumsum(joint)])
        s_a, s_b = np.sort(rng.uniform(0.0, cum[-1], 2))
        ia = min(int(np.searchsorted(cum, s_a, side="right")) - 1, len(joint) - 1)
        ib = min(int(np.searchsorted(cum, s_b, side="right")) - 1, len(joint) - 1)
        fails += 1
        if ia == ib or joint[ia] <= 0.0 or joint[ib] <= 0.0:  # within one straight segment already
            continue
        tried["partial"] += 1
        q_a = p.q[ia] + (s_a - cum[ia]) / joint[ia] * (p.q[ia + 1] - p.q[ia])
        q_b = p.q[ib] + (s_b - cum[ib]) / joint[ib] * (p.q[ib + 1] - p.q[ib])
        # The chord between the two points bounds the shortcut's length from below; the whole segments they lie
        # on bound the stretch it replaces from above.
        chord = p.chord(q_a, q_b)
        mid = sum(p.seg[ia + 1:ib])
        if chord >= p.seg[ia] + mid + p.seg[ib] - EPS_M:
            continue
        old = p.length(q_a, p.q[ia + 1]) + mid + p.length(p.q[ib], q_b)
        if chord >= old - EPS_M:
            continue
        new = p.length(q_a, q_b)
        free = p.world.motion_free
        if new >= old - EPS_M or not (free(q_a, q_b) and free(p.q[ia], q_a) and free(q_b, p.q[ib + 1])):
            continue
        head, tail = p.length(p.q[ia], q_a), p.length(q_b, p.q[ib + 1])
        p.q = [*p.q[:ia + 1], q_a, q_b, *p.q[ib + 1:]]
        p.seg = [*p.seg[:ia], head, new, tail, *p.seg[ib + 1:]]
        accepted["partial"] += 1
        fails = 0
    return draws


def shortcut_tool_path(world: World, joint_path: Sequence[Sequence[float]], deadline: float, *,
                       goals: Sequence[np.ndarray] = (), rng: np.random.Generator | None = None,
                       patience: int = 0, max_draws: int | None = None) -> ShortcutResult:
    """Shorten a valid joint path (n, dof) for its tool path (module docstring): greedy, then goal switching among
    `goals` (valid cutting configurations), then partial shortcuts until `patience` tries in a row fail (0: none)
    or `max_draws` pairs were drawn (None: no limit), all stopping at `deadline` (time.monotonic) with what was
    found."""
    t0 = time.monotonic()
    p = _Path(world, joint_path)
    raw = p.total
    tried = {"greedy": 0, "goal": 0, "partial": 0}
    accepted = dict(tried)
    draws = 0
    if len(p.q) >= 3:
        greedy(p, deadline, tried, accepted)
    if goals and len(p.q) >= 2:
        switch_goal(p, goals, deadline, tried, accepted)
        if accepted["goal"] and len(p.q) >= 3:
            greedy(p, deadline, tried, accepted)
    if patience > 0:
        draws = partial_shortcuts(p, rng if rng is not None else np.random.default_rng(0), patience, deadline,
                                  tried, accepted, max_draws)
    # Pieces shorter than the checker's step add nothing but waypoints.
    keep = [0, *(k for k in range(1, len(p.q)) if np.max(np.abs(p.q[k] - p.q[k - 1])) > 1e-9)]
    q = np.array([p.q[k] for k in keep])
    return ShortcutResult(joint_path=q, length_m=p.total, raw_length_m=raw, tried=tried, accepted=accepted,
                          seconds=time.monotonic() - t0, draws=draws)


SMOOTH_RESERVE_S = 0.02
"""Budget (s) left untouched by path shortcutting, for the caller's bookkeeping."""


def shortcut_result(result: PlanResult, world: World, deadline: float, *, goals: Sequence[np.ndarray] = (),
                    rng: np.random.Generator | None = None, patience: int = 0, max_draws: int | None = None) -> None:
    """Shortcut a successful plan's joint path in place (`shortcut_tool_path`: the greedy
    pass; with `goals` (valid cutting configurations) goal switching, with `patience` > 0 partial shortcuts) where
    that shortens its tool path; details["smoothing"] keeps the raw path's length and waypoint count,
    timing["smoothing"] the time taken."""
    short = shortcut_tool_path(world, result.joint_path, deadline, goals=goals, rng=rng, patience=patience,
                               max_draws=max_draws)
    info = {"raw_path_length_m": float(result.path_length_m), "raw_waypoints": len(result.joint_path),
            "waypoints": len(short.joint_path), "segments_tried": sum(short.tried.values()),
            "accepted": short.accepted, "partial_draws": short.draws, "seconds": short.seconds}
    if sum(short.accepted.values()):
        length = tool_path_length(world, short.joint_path)
        if length < float(result.path_length_m):
            result.joint_path = short.joint_path.tolist()
            result.tool_path = [world.fk(q).as_list() for q in short.joint_path]
            result.path_length_m = length
    result.timing["smoothing"] = short.seconds
    result.details["smoothing"] = info


def polish_result(result: PlanResult, world: World, deadline: float, polish_s: float, *, patience: int,
                  seed: int, goals: Sequence[np.ndarray] = (), max_draws: int | None = None) -> None:
    """`shortcut_result` of a successful plan for at most `polish_s` (and not past `deadline`): the greedy pass, goal
    switching among `goals`, partial shortcuts until `patience` tries in a row fail or `max_draws` pairs were drawn
    (from a generator seeded by `seed`); with `polish_s` 0 the greedy pass alone, up to `deadline`. Where neither
    time limit binds, the result depends on `seed` alone."""
    if polish_s > 0:
        shortcut_result(result, world, min(time.monotonic() + polish_s, deadline), goals=goals,
                        rng=np.random.default_rng(seed), patience=patience, max_draws=max_draws)
    else:
        shortcut_result(result, world, deadline)
