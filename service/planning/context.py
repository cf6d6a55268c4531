"""What a planner gets from where it runs: `PlanContext` (world factory, retrieved experience, actor, timing).

Every planner implements ``plan(scene, *, budget_s, seed, context) -> PlanResult`` (`service.planning.planners`)
and takes from `context` what it needs and nothing else:

    context.world(scene)       the scene's planning World (`WorldProvider`: built by the one factory,
                               `service.sim.world.WorldConfig.build`, cached per process; never closed by a planner)
    context.retrieve(scene)    the most similar experience of the base, or None (timed into timing["retrieval"])
    context.policy()           the original agent's actor (raises `Unavailable` where none is loaded)
    context.timing             seconds by key; `context.stats` (WorldStats) gets IK and collision time

The API's workers (`service.planning.worker`) and the benchmark harness (`bench.planners`) build their contexts
from the same pieces (a `WorldProvider` over `PLANNING`, an `ExperienceBase`, `cached_actor`), and both run a plan
through `run_plan`: hence the service plans exactly what the benchmark measured.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from service.experience.experience import Experience
from service.experience.similarity import FeatureIndex, Match, RetrievalFeatures
from service.lru import LRU
from service.planning.errors import Unavailable
from service.scene.models import ExperienceRef, PlanResult, Scene, scene_digest
from service.sim.world import PLANNING, GoalRegion, World, WorldConfig, WorldStats


@dataclass(frozen=True)
class RetrievedExperience:
    """An experience of the base and its similarity (SIM, paper §3.1.3) to the scene it was retrieved for."""

    experience: Experience
    similarity: float

    @property
    def ref(self) -> ExperienceRef:
        return ExperienceRef(id=self.experience.id, similarity=round(float(self.similarity), 6))


class ExperienceBase:
    """A retrieval index over experiences' features, with a loader for the experience behind a match.

    `from_experiences` holds whole experiences in memory (the harness, from a base file); the API's workers build
    one from the store's feature rows and load an experience by id when it is retrieved."""

    def __init__(self, ids: Sequence[str], features: Sequence[RetrievalFeatures], load: Callable[[str], Experience],
                 scene_of: dict[str, str] | None = None):
        self.index = FeatureIndex()
        self.index.add_many(list(ids), list(features))
        self.load = load
        self.scene_of = dict(scene_of or {})

    @classmethod
    def from_experiences(cls, experiences: Iterable[Experience]) -> "ExperienceBase":
        by_id = {e.id: e for e in experiences}
        return cls(list(by_id), [e.features for e in by_id.values()], by_id.__getitem__,
                   {e.id: e.source_scene_id for e in by_id.values()})

    @classmethod
    def from_file(cls, path: str | Path) -> "ExperienceBase":
        """A `pickbrain.experience-base/1` file (validated in full on load)."""
        from service.experience.build import load_base_file

        return cls.from_experiences(Experience.from_dict(d, validate=False) for d in load_base_file(path))

    def __len__(self) -> int:
        return len(self.index)

    def top_k(self, features: RetrievalFeatures, k: int) -> list[Match]:
        return self.index.top_k(features, k)

    def ranked(self, features: RetrievalFeatures, rank: int = 1) -> RetrievedExperience | None:
        """The rank-th most similar experience (1: the most similar), or None if the base has fewer."""
        matches = self.index.top_k(features, rank) if len(self.index) else []
        if len(matches) < rank:
            return None
        m = matches[rank - 1]
        return RetrievedExperience(self.load(m.id), float(m.similarity))


class WorldProvider:
    """Planning Worlds built by `config.build`, cached per process by a key (the scene's content digest).

    The cache holds `cache_size` worlds (default 1): every World loaded in a PyBullet client makes every contact
    query pay for its bodies (0.07 ms per `in_collision` with one 40-obstacle scene loaded, 4 ms with 100), so one
    scene at a time keeps every planner's checks as cheap in the service as in the harness; repeated steps and
    plans of one scene reuse its World."""

    def __init__(self, config: WorldConfig = PLANNING, cache_size: int = 1):
        self.config = config
        self._worlds: LRU[str, World] = LRU(cache_size, on_evict=World.close)

    def world(self, scene: Scene, key: str) -> World:
        """The World of `scene`, cached under `key` (its content digest)."""
        return self._worlds.get_or(key, lambda: self.config.build(scene))

    def __contains__(self, key: str) -> bool:
        return key in self._worlds

    def clear(self) -> None:
        self._worlds.clear()


def _scene_key(scene: Scene) -> str:
    return scene_digest(scene.model_dump(mode="json"))


class PlanContext:
    """One plan's (or one step's) view of where it runs; see the module docstring.

    worlds: the process's WorldProvider; scene_key: the scene's cache key (digest) if the caller has it;
    base: the experience base, or a callable returning it (read when first retrieved; the API's index is
    refreshed from the store); features: scene -> retrieval features (cached by the caller);
    policy: callable returning the actor; rank: which similarity rank `retrieve` returns (ablations);
    goal: a goal region stricter than the WorldProvider's (a request's delta / epsilon), else None."""

    def __init__(self, worlds: WorldProvider, *, scene_key: str | None = None,
                 base: ExperienceBase | Callable[[], ExperienceBase] | None = None,
                 features: Callable[[Scene], Any] | None = None,
                 policy: Callable[[], Any] | None = None, rank: int = 1, goal: GoalRegion | None = None):
        self.worlds = worlds
        self.goal = goal or worlds.config.goal
        self.scene_key = scene_key
        self._base = base
        self._features = features
        self._policy = policy
        self.rank = int(rank)
        self.timing: dict[str, float] = {}
        self.stats = WorldStats()
        self._retrieved: dict[str, RetrievedExperience | None] = {}
        self._keys: dict[str, str] = {}

    def world(self, scene: Scene) -> World:
        """The scene's planning World, recording into this context's stats and testing its goal region."""
        if self.scene_key is None and scene.id not in self._keys:
            self._keys[scene.id] = _scene_key(scene)  # the content digest, once per scene and plan
        world = self.worlds.world(scene, self.scene_key or self._keys[scene.id])
        world.stats, world.goal = self.stats, self.goal
        return world

    def base(self) -> ExperienceBase | None:
        return self._base() if callable(self._base) else self._base

    def features(self, scene: Scene):
        if self._features is not None:
            return self._features(scene)
        from service.scene.features import compute_features

        return compute_features(scene)

    def retrieve(self, scene: Scene) -> RetrievedExperience | None:
        """The experience of similarity rank `self.rank` for `scene` (None: empty base or no base), retrieved
        once per context; the time (features and index query) goes to timing["retrieval"]."""
        if scene.id not in self._retrieved:
            t = time.perf_counter()
            base = self.base()
            self._retrieved[scene.id] = base.ranked(self.features(scene), self.rank) if base is not None else None
            self.timing["retrieval"] = self.timing.get("retrieval", 0.0) + time.perf_counter() - t
        return self._retrieved[scene.id]

    def policy(self):
        if self._policy is None:
            raise Unavailable("no actor in this context")
        return self._policy()

    @classmethod
    def local(cls, model_path: str | Path | None = None, base: ExperienceBase | str | Path | None = None,
              rank: int = 1, worlds: "WorldProvider | None" = None, features: Any = None) -> "PlanContext":
        """A context for planning in this process (the harness, tests, scripts): the process's WorldProvider
        over `PLANNING` (or `worlds`), the actor at `model_path` (default `models/actor.pt`) and the experience
        base `base` (an ExperienceBase, or a base file's path; default: `models/experiences.json` if it exists,
        else none); `features`: the scene's retrieval features if already computed."""
        from service.agent.policy import DEFAULT_MODEL, cached_actor, resolve_model

        if base is None and Path(resolve_model(DEFAULT_BASE)).exists():
            base = resolve_model(DEFAULT_BASE)
        if isinstance(base, (str, Path)):
            base = _base_file(str(base))
        model = model_path or DEFAULT_MODEL
        return cls(worlds or local_worlds(), base=base, policy=lambda: cached_actor(model), rank=rank,
                   features=None if features is None else (lambda scene: features))


DEFAULT_BASE = "models/experiences.json"
_local: dict[str, Any] = {}


def local_worlds() -> WorldProvider:
    """This process's WorldProvider over `PLANNING` (one per process: worlds left in the client would slow every
    contact query)."""
    if "worlds" not in _local:
        _local["worlds"] = WorldProvider()
    return _local["worlds"]


def _base_file(path: str) -> ExperienceBase:
    """A base file loaded once per process."""
    key = "base:" + path
    if key not in _local:
        _local[key] = ExperienceBase.from_file(path)
    return _local[key]


def run_plan(planner, scene: Scene, *, budget_s: float, seed: int, context: PlanContext) -> PlanResult:
    """`planner.plan(...)` with the context's IK and collision time and retrieval in the result's timing: the
    one way the API's workers and the benchmark harness run a planner."""
    result = planner.plan(scene, budget_s=budget_s, seed=seed, context=context)
    timing = dict(result.timing)
    timing.update({k: v for k, v in context.timing.items() if k not in timing})
    timing["ik"], timing["collision"] = context.stats.ik, context.stats.collision
    result.timing = timing
    return result
