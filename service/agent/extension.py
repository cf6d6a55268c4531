"""Per-scene observation extensions of the original agent (`service.agent.observation.EXTENSIONS`), computed
once per scene and appended to the 20-D observation by the training environment, the planners and `/v1/step`
alike, so that what an actor sees is the same everywhere.

- "none": the paper's 20-D observation.
- "fan": the clearance fan around k (`observation.fan_features`; it depends on the scene only).
- "approach": the cutting approach the demonstrator chooses for the scene (`scripted.choose_approach`: clearance,
  reachability and dry runs of its step rule in the planning World, from what the scene says at run time), as
  `observation.approach_features`. The actor is then told which way to go in, and left to learn how.

With "approach" the observation's tool pose is also taken from the chosen approach's aim point
(`scripted.aim_frame`): `scene_view` gives both (a `View`), `scene_views` one per rollout of a plan with restarts
(the choice's alternatives).

`chosen` (the whole `scripted.Choice`, its dry run included) and `chosen_approach` are memoised per scene content,
World margin, goal region and aim points (choose_approach is deterministic, and costs 0.03-0.7 s a scene,
`bench/choice.py`; whether its dry run reached depends on the goal region, which a request may make stricter): a
training worker meets each scene many times, a robot calling `/v1/step` once per move, and `auto`'s augment agent
finds the choice `auto` made. The benchmark harness calls `forget_choices` before every plan, so that each plan pays
for its own choice.
"""
from __future__ import annotations

import threading
from typing import NamedTuple

import numpy as np

from service.agent.observation import EXTENSIONS, approach_features, fan_features
from service.agent.scripted import AIMS, Approach, Choice, aim_frame, choose_approach
from service.agent.scripted import warm_up as warm_up_choice
from service.lru import LRU
from service.scene.frames import TargetFrame
from service.scene.models import scene_digest

CHOICE_CACHE = 4096
"""Scenes whose choice a process keeps (a few kB each, the dry run's path included)."""

_choices: LRU[tuple, Choice] = LRU(CHOICE_CACHE)
_choices_lock = threading.Lock()


def _scene_key(world, aims) -> tuple:
    return (scene_digest(world.scene.model_dump(mode="json")), float(world.margin), float(world.goal.delta),
            float(world.goal.epsilon), tuple(aims))


def chosen(world, frame: TargetFrame | None = None, deadline: float | None = None, aims=AIMS) -> Choice:
    """`choose_approach(world, frame, deadline=deadline, aims=aims)`, computed once per scene content, margin, goal
    region and aim points in this process; a choice the deadline cut short is returned but not kept."""
    key = _scene_key(world, aims)
    with _choices_lock:
        hit = _choices.get(key)
    if hit is None:
        hit = choose_approach(world, frame, deadline=deadline, aims=aims)
        if not hit.truncated:
            with _choices_lock:
                _choices.put(key, hit)
    return hit


def chosen_approach(world, frame: TargetFrame | None = None, deadline: float | None = None, aims=AIMS) -> Approach:
    """The approach of `chosen(world, frame, deadline, aims)`."""
    return chosen(world, frame, deadline, aims).approach


def forget_choices() -> None:
    """Empty this process's memo of choices."""
    with _choices_lock:
        _choices.clear()


def _check_kind(kind: str) -> None:
    if kind not in EXTENSIONS:
        raise ValueError(f"unknown observation extension {kind!r}; known: {sorted(EXTENSIONS)}")


def warm_up(kind: str, world) -> None:
    """Build, before a timed plan, what every scene's extension of kind `kind` shares in this process: for
    "approach" the approach choice's hand proxy and candidate orientations (`scripted.warm_up`); the other kinds
    share nothing."""
    _check_kind(kind)
    if kind == "approach":
        warm_up_choice(world)


def scene_extension(kind: str, world, frame: TargetFrame, deadline: float | None = None) -> np.ndarray | None:
    """The scene's extension of kind `kind` as observed ((EXTENSIONS[kind],) float32), None for "none";
    `deadline` (time.monotonic()) bounds the approach choice (`chosen_approach`)."""
    _check_kind(kind)
    if kind == "none":
        return None
    if kind == "fan":
        return fan_features(world.scene, frame)
    # the extension alone: an actor observes it from the approach's aim point (`scene_view` gives both)
    return scene_view(kind, world, frame, deadline).extra


class View(NamedTuple):
    """What a rollout observes of its scene besides the configuration: the extension appended to the 20-D
    observation, and the frame the observation's tool pose is taken in (T_k, moved to the approach's aim point,
    `scripted.Approach.aim`; only positions move, so actions mean the same in both)."""

    extra: np.ndarray | None
    frame: TargetFrame


def scene_views(kind: str, world, frame: TargetFrame, deadline: float | None = None, n: int = 1,
                aims=AIMS) -> list[View]:
    """The views a plan's first n rollouts observe in turn, as far as there are any: the scene's (`scene_extension`
    in the chosen approach's aim frame), then for "approach" one per alternative of the choice
    (`scripted.Choice.alternatives`, best first); other kinds have one view, T_k itself. `aims`: the choice's aim
    points (`scripted.AIMS`; `AIMS[:1]`, k alone, for the ablation)."""
    if kind != "approach":
        return [View(scene_extension(kind, world, frame, deadline), frame)]
    choice = chosen(world, frame, deadline, aims)
    return [View(approach_features(a.direction, a.rolls[0]), aim_frame(frame, a))
            for a in (choice.approach, *choice.alternatives)[:n]]


def scene_view(kind: str, world, frame: TargetFrame, deadline: float | None = None) -> View:
    """The view of a plan's first rollout (`scene_views`): what the training environment and `/v1/step` observe."""
    return scene_views(kind, world, frame, deadline)[0]
