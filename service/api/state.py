"""What one running service holds: settings, store, worker pool, API keys, metrics, background jobs.

`ServiceState.start()` (the app's lifespan) connects the store (migrating and seeding the embedded SQLite
default) and warms the worker pool; `stop()` undoes it. A database that cannot be reached at start does not
stop the service: /readyz reports it until it can.
"""
from __future__ import annotations

import asyncio
import hashlib
import hmac
import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import text

from service.api.metrics import Metrics
from service.api.settings import Settings
from service.planning import usecases
from service.planning.pool import PlanningPool, PoolUnavailable, QueueFull
from service.store import make_engine, make_session_factory, migrations_at_head, upgrade
from service.store import repository as repo

log = logging.getLogger("pickbrain.api")

ROLE_RANK = {"robot": 1, "admin": 2}


class KeyRing:
    """The configured API keys (`PICKBRAIN_API_KEYS`), held only as sha256 digests. A presented key is hashed
    once and compared with every digest in constant time (no early exit). Keys provisioned in the store
    (`pickbrain db add-key`, hashed there) are honoured too (`deps.authenticate`). Configured keys are not
    copied into the store, so removing one from the configuration revokes it."""

    def __init__(self, pairs: list[tuple[str, str]]):
        self._entries = [(hashlib.sha256(key.encode()).digest(), role) for role, key in pairs]

    @property
    def development(self) -> bool:
        return not self._entries

    def role_of(self, key: str) -> str | None:
        presented = hashlib.sha256(key.encode()).digest()
        role = None
        for digest, r in self._entries:
            if hmac.compare_digest(presented, digest):
                role = r
        return role


class SceneCache:
    """Registered scenes by content id (immutable, so never stale), least recently used dropped first."""

    def __init__(self, size: int = 256):
        self.size = size
        self._items: OrderedDict[str, dict] = OrderedDict()

    def get(self, scene_id: str) -> dict | None:
        doc = self._items.get(scene_id)
        if doc is not None:
            self._items.move_to_end(scene_id)
        return doc

    def put(self, scene_id: str, doc: dict) -> None:
        self._items[scene_id] = doc
        self._items.move_to_end(scene_id)
        while len(self._items) > self.size:
            self._items.popitem(last=False)


@dataclass
class StoreStatus:
    connected: bool = False
    error: str | None = None
    seed: str | None = None


@dataclass
class ServiceState:
    settings: Settings
    metrics: Metrics = field(default_factory=Metrics)
    store: StoreStatus = field(default_factory=StoreStatus)
    scenes: SceneCache = field(default_factory=SceneCache)
    keys: KeyRing = field(init=False)
    pool: PlanningPool = field(init=False)
    jobs: "BuildRunner" = field(init=False)

    def __post_init__(self) -> None:
        s = self.settings
        self.keys = KeyRing(s.keys_by_role)
        self.engine = make_engine(s.database_url)
        self.sessions = make_session_factory(self.engine)
        config = usecases.WorkerConfig(database_url=s.database_url, model_path=str(s.model_path),
                                       world_cache_size=s.world_cache_size)
        self.pool = PlanningPool(s.workers, s.queue_capacity, initializer=usecases.init_worker,
                                 initargs=(config,), start_method=s.start_method)
        self.metrics.bind_pool(self.pool)
        self.jobs = BuildRunner(self)

    # -- lifecycle ----------------------------------------------------------------------------------------
    async def start(self) -> None:
        await asyncio.to_thread(self._start_store)
        # Alembic logs every MigrationContext at INFO, i.e. every /readyz; the upgrade above was the news.
        logging.getLogger("alembic.runtime.migration").setLevel(logging.WARNING)
        await self.pool.start(usecases.warm_up, self.settings.warmup_timeout_s)
        actor = [w for w in self.pool.workers.values() if not w.get("actor_loaded")]
        if actor:
            log.warning("actor not loaded (%s): planners original and augment answer 503",
                        actor[0].get("actor_error"))

    async def stop(self) -> None:
        await self.jobs.close()
        await self.pool.close()
        self.engine.dispose()

    def _start_store(self) -> None:
        s = self.settings
        try:
            if s.upgrade_on_start:
                upgrade(s.database_url)
            with self.sessions() as session:
                if s.upgrade_on_start:
                    self.store.seed = usecases.seed_experience_base(session, s.database_url, s.seed_experiences)
                else:
                    session.execute(text("SELECT 1"))
            self.store.connected = True
        except Exception as exc:  # reported by /readyz; the service keeps running
            self.store.error = f"{type(exc).__name__}: {exc}"
            log.error("store not ready: %s", self.store.error)

    # -- readiness ----------------------------------------------------------------------------------------
    def readiness(self) -> dict[str, Any]:
        checks: dict[str, dict[str, Any]] = {}
        try:
            with self.engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            checks["database"] = {"ok": True, "detail": f"{self.engine.dialect.name} reachable"}
        except Exception as exc:
            at_start = f" (at start: {self.store.error})" if self.store.error else ""
            checks["database"] = {"ok": False,
                                  "detail": f"unreachable: {type(exc).__name__}: {exc}"[:500] + at_start[:300]}
        if checks["database"]["ok"]:
            try:
                at_head = migrations_at_head(self.engine)
                checks["migrations"] = {"ok": at_head, "detail": None if at_head else
                                        "schema not at head: run `pickbrain db upgrade`"}
            except Exception as exc:
                checks["migrations"] = {"ok": False, "detail": f"{type(exc).__name__}: {exc}"[:500]}
            try:
                with self.sessions() as session:
                    n = repo.count_experiences(session)
                detail = f"{n} experiences" + (f"; at start: {self.store.seed}" if self.store.seed else "")
                checks["experiences"] = {"ok": True, "detail": detail}
            except Exception as exc:
                checks["experiences"] = {"ok": False, "detail": f"{type(exc).__name__}: {exc}"[:500]}
        else:
            checks["migrations"] = {"ok": False, "detail": "database unreachable"}
        workers = list(self.pool.workers.values())
        broken = [w for w in workers if not w.get("ok")]
        st = self.pool.stats()
        checks["pool"] = {"ok": st["warm"] and not broken,
                          "detail": f"{len(workers)}/{st['size']} workers warm, {st['in_flight']}/{st['capacity']} "
                                    f"slots in use, {st['rejected']} refused, {st['restarts']} restarts"
                                    + (f"; {broken[0].get('error')}" if broken else "")}
        loaded = bool(workers) and all(w.get("actor_loaded") for w in workers)
        reason = next((w.get("actor_error") for w in workers if w.get("actor_error")), None)
        checks["actor"] = {"ok": loaded, "detail": "loaded" if loaded else
                           f"not loaded: {reason or 'no worker'}; original/augment answer 503"}
        missing = {k: v for w in workers for k, v in ((w.get("primed") or {}).get("planners_missing") or {}).items()}
        checks["planners"] = {"ok": not missing, "detail": "all planners importable" if not missing else
                              "; ".join(f"{k}: {v}" for k, v in sorted(missing.items()))[:500]}
        needed = ["database", "migrations", "pool"] + (["actor"] if self.settings.require_actor else [])
        ready = all(checks[k]["ok"] for k in needed)
        return {"ready": ready, "status": "ready" if ready else "not ready", "checks": checks}


class BuildRunner:
    """Experience builds as background jobs: the job row is created by the route, the exploration runs on a
    planning worker (which writes progress to the row), at most `build_concurrency` at a time. A build that
    finds the queue full waits for a slot rather than failing."""

    def __init__(self, state: ServiceState):
        self.state = state
        self._sem: asyncio.Semaphore | None = None
        self._tasks: set[asyncio.Task] = set()

    def submit(self, job_id: str, req: dict[str, Any]) -> None:
        if self._sem is None:
            self._sem = asyncio.Semaphore(self.state.settings.build_concurrency)
        task = asyncio.create_task(self._run(job_id, req))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _run(self, job_id: str, req: dict[str, Any]) -> None:
        status = "failed"
        try:
            async with self._sem:
                while True:
                    try:
                        await self.state.pool.run(usecases.build_experience, req)
                        status = "done"
                        return
                    except QueueFull:
                        await asyncio.sleep(1.0)
        except (PoolUnavailable, asyncio.CancelledError) as exc:
            msg = "service stopped" if isinstance(exc, asyncio.CancelledError) else str(exc)
            await asyncio.to_thread(self._fail, job_id, msg)
            if isinstance(exc, asyncio.CancelledError):
                raise
        except Exception:  # the worker recorded why on the job row
            log.info("build job %s failed", job_id, exc_info=True)
        finally:
            self.state.metrics.jobs.labels("build_experience", status).inc()

    def _fail(self, job_id: str, message: str) -> None:
        try:
            with self.state.sessions() as session:
                repo.update_job(session, job_id, status="failed", message=message)
        except Exception:
            log.warning("could not mark job %s failed", job_id, exc_info=True)

    async def close(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
