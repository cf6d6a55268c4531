"""Building, exporting and importing an experience base (paper §3.1.2: one experience per typical complex scene).

- `build_base(scene_paths, database_url, workers, seed)` explores every scene (`service.experience.explore`) in a
  pool of `workers` processes (spawned; each process gets its own PyBullet client through `get_client`, and BLAS
  at one thread so two workers on two cores do not oversubscribe them), and stores each experience in its own
  transaction as it arrives (`repository.add_experience`). It is **resumable**: a scene whose experience id
  (`exp-<scene id>`, `explore.experience_id`) is already in the store is skipped, so an interrupted build is
  finished by running the same command again. Scene i's exploration seed is derived from (`seed`, scene id),
  not from its position in the list or the worker that ran it, so a rebuild gives the same experiences.
- `export_base(database_url, path)` writes the whole base as one JSON file
  `{"format": "pickbrain.experience-base/1", "experiences": [<pickbrain.experience/1 document>, ...]}`
  (ordered by id, one document per line); `import_base(path, database_url)` validates every document in full
  (`Experience.from_dict`) and stores the new ones in one transaction (ids already stored are skipped, or
  replaced with `replace=True`). The service loads the same file into an empty embedded store on start.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Iterable

BASE_FORMAT = "pickbrain.experience-base/1"
_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def scene_seed(seed: int, scene_id: str) -> int:
    """The exploration seed of one scene: the first 4 bytes of sha256("<seed>/<scene id>")."""
    return int.from_bytes(hashlib.sha256(f"{int(seed)}/{scene_id}".encode()).digest()[:4], "little")


@dataclass
class BuildReport:
    built: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    scene_times_s: dict[str, float] = field(default_factory=dict)
    stats: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per built experience id: path length, risk cells (found / with models), risk share, timing."""

    def to_dict(self) -> dict[str, Any]:
        return {"built": self.built, "skipped": self.skipped, "failed": self.failed, "wall_s": round(self.wall_s, 1),
                "scene_times_s": self.scene_times_s, "stats": self.stats}


def _work(task: tuple[str, int, dict[str, Any]]) -> dict[str, Any]:
    """One scene in a worker process -> the stored document, its features and a summary."""
    path, base_seed, params_dict = task
    from service.experience.experience import features_to_dict
    from service.experience.explore import ExploreParams, experience_document, explore
    from service.scene.models import load_scene

    t = time.perf_counter()
    scene = load_scene(path)
    result = explore(scene, seed=scene_seed(base_seed, scene.id), params=ExploreParams.from_dict(params_dict))
    doc = experience_document(result)
    st = result.stats
    return {"doc": doc, "features": features_to_dict(result.experience.features), "wall_s": time.perf_counter() - t,
            "summary": {"scene_id": scene.id, "path_cells": st["path_length_cells"], "risk_cells": st["n_risk"],
                        "cells_with_models": st["n_risk_cells_with_models"], "risk_share": st["risk_share"],
                        "risk_share_near_k": st["risk_share_near_k"], "goal_cell_is_risk": st["goal_cell_is_risk"],
                        "timing": st["timing"],
                        "deep_valid": [c["deep"]["valid"] for c in st["path"] if c.get("deep")],
                        "deep_attempts": [c["deep"]["attempts"] for c in st["path"] if c.get("deep")]}}


def _stored_ids(session, ids: Iterable[str]) -> set[str]:
    from service.store import repository as repo

    found = set()
    for i in ids:
        try:
            repo.get_experience(session, i)
            found.add(i)
        except repo.NotFoundError:
            pass
    return found


def _sessions(database_url: str):
    from service.store.db import make_engine, make_session_factory, upgrade

    upgrade(database_url)
    engine = make_engine(database_url)
    return engine, make_session_factory(engine)


def build_base(scene_paths: Iterable[str | os.PathLike], database_url: str, workers: int = 2, seed: int = 0,
               params: Any = None, log: Callable[[str], None] | None = None) -> BuildReport:
    """Explore every scene not yet in the store and store its experience (see the module docstring).

    `params`: an `ExploreParams` (default: its defaults). `log` gets one line per event (default: stdout)."""
    from service.experience.explore import ExploreParams, experience_id
    from service.scene.models import load_scene
    from service.store import repository as repo

    say = log or (lambda line: print(line, flush=True))
    params = params if params is not None else ExploreParams()
    t0 = time.perf_counter()
    report = BuildReport()
    paths = sorted(str(p) for p in scene_paths)
    ids = {}
    for p in paths:
        ids[p] = experience_id(load_scene(p).id)
    engine, sessions = _sessions(database_url)
    try:
        with sessions() as session:
            present = _stored_ids(session, ids.values())
        todo = [p for p in paths if ids[p] not in present]
        report.skipped = sorted(ids[p] for p in paths if ids[p] in present)
        say(f"{len(paths)} scenes: {len(report.skipped)} already stored, {len(todo)} to explore "
            f"with {workers} worker(s), seed {seed}")

        def stored(res: dict[str, Any], n_done: int) -> None:
            doc = res["doc"]
            with sessions() as session:
                repo.add_experience(session, doc, res["features"])
            s = res["summary"]
            report.built.append(doc["id"])
            report.scene_times_s[doc["id"]] = round(res["wall_s"], 2)
            report.stats[doc["id"]] = s
            elapsed = time.perf_counter() - t0
            eta = elapsed / n_done * (len(todo) - n_done)
            say(f"[{n_done}/{len(todo)}] {doc['id']}: {s['risk_cells']}/{s['path_cells']} risk cells "
                f"({s['cells_with_models']} with models), {res['wall_s']:.1f} s; elapsed {elapsed / 60:.1f} min, "
                f"eta {eta / 60:.1f} min")

        def failed(path: str, exc: BaseException, n_done: int) -> None:
            report.failed[ids[path]] = f"{type(exc).__name__}: {exc}"
            say(f"[{n_done}/{len(todo)}] {ids[path]}: FAILED {type(exc).__name__}: {exc}")

        tasks = [(p, int(seed), params.to_dict()) for p in todo]
        if workers <= 1 or len(tasks) <= 1:
            for n, task in enumerate(tasks, 1):
                try:
                    res = _work(task)
                except Exception as exc:
                    failed(task[0], exc, n)
                    continue
                stored(res, n)
        else:
            saved = {k: os.environ.get(k) for k in _BLAS_ENV}
            os.environ.update({k: "1" for k in _BLAS_ENV})  # inherited by the spawned workers
            try:
                with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
                    pending: dict[Future, str] = {pool.submit(_work, t): t[0] for t in tasks}
                    n = 0
                    while pending:
                        done, _ = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in done:
                            path = pending.pop(fut)
                            n += 1
                            exc = fut.exception()
                            if exc is not None:
                                failed(path, exc, n)
                            else:
                                try:
                                    stored(fut.result(), n)
                                except Exception as e:  # e.g. a concurrent builder stored it first
                                    failed(path, e, n)
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
    finally:
        engine.dispose()
    report.wall_s = time.perf_counter() - t0
    say(f"built {len(report.built)}, skipped {len(report.skipped)}, failed {len(report.failed)} "
        f"in {report.wall_s / 60:.1f} min")
    return report


def export_base(database_url: str, path: str | os.PathLike) -> int:
    """Write every stored experience to one `pickbrain.experience-base/1` file; returns the count."""
    from service.store import repository as repo

    engine, sessions = _sessions(database_url)
    try:
        with sessions() as session:
            ids, offset = [], 0
            while True:
                page = repo.list_experiences(session, limit=1000, offset=offset)
                ids += [s.id for s in page]
                offset += len(page)
                if len(page) < 1000:
                    break
            docs = [repo.get_experience(session, i) for i in sorted(ids)]
    finally:
        engine.dispose()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = ",\n".join(json.dumps(d, separators=(",", ":"), allow_nan=False) for d in docs)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(f'{{"format": "{BASE_FORMAT}", "experiences": [\n{lines}\n]}}\n')
    tmp.replace(out)
    return len(docs)


def load_base_file(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The documents of a base file, each validated (ValueError naming the entry and field)."""
    from service.experience.experience import Experience

    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or data.get("format") != BASE_FORMAT:
        raise ValueError(f"format: expected {BASE_FORMAT!r}")
    docs = data.get("experiences")
    if not isinstance(docs, list):
        raise ValueError("experiences: expected a list")
    for i, doc in enumerate(docs):
        try:
            Experience.from_dict(doc)
        except ValueError as e:
            raise ValueError(f"experiences[{i}].{e}") from None
    return docs


def import_base(path: str | os.PathLike, database_url: str, replace: bool = False) -> dict[str, list[str]]:
    """Store a base file's experiences (one transaction). Ids already stored are skipped, or replaced when
    `replace`; returns {"imported": [...], "skipped": [...]}."""
    from service.experience.experience import Experience, features_to_dict
    from service.store import repository as repo

    docs = load_base_file(path)
    engine, sessions = _sessions(database_url)
    try:
        with sessions() as session:
            present = _stored_ids(session, [d["id"] for d in docs])
            if replace:
                for i in sorted(present):
                    repo.delete_experience(session, i)
                present = set()
            items = [(d, features_to_dict(Experience.from_dict(d).features)) for d in docs if d["id"] not in present]
            if items:
                repo.add_experiences(session, items)
    finally:
        engine.dispose()
    return {"imported": [d["id"] for d, _ in items], "skipped": sorted(present)}


def main() -> int:  # pragma: no cover - `python -m service.experience.build` is a thin alias of the CLI
    from service.cli import main as cli_main

    return cli_main(["experiences", *sys.argv[1:]])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
