"""The store on SQLite (a temporary file) and PostgreSQL (a throwaway schema of database `test`).

Self-contained: no conftest fixtures. PostgreSQL cases skip, saying why, when 127.0.0.1:5432 does not answer.
"""
from __future__ import annotations

import hashlib
import json
import uuid
from datetime import UTC
from pathlib import Path

import numpy as np
import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from sqlalchemy import event, func, inspect, select, text

from conftest import postgres_schema  # tests/ is on sys.path under pytest
from service.store import repository as repo
from service.store.db import alembic_config, make_engine, make_session_factory, migrations_at_head, upgrade
from service.store.models import ApiKey, Base, Experience

TABLES = {"experiences", "scenes", "plans", "api_keys", "jobs"}
REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def db_url(request, tmp_path):
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'store.db'}"
        return
    with postgres_schema("pb_test") as url:
        yield url


@pytest.fixture
def engine(db_url):
    eng = make_engine(db_url)
    yield eng
    eng.dispose()


@pytest.fixture
def sessions(db_url, engine):
    upgrade(db_url)
    return make_session_factory(engine)


@pytest.fixture
def session(sessions):
    with sessions() as s:
        yield s


def _experience(exp_id: str, robot: str = "panda", p_obs: float = 0.1) -> tuple[dict, dict]:
    doc = {
        "format": "pickbrain.experience/1",
        "id": exp_id,
        "robot": robot,
        "source_scene_id": f"scene-{exp_id}",
        "risk_cells": [{"center": [0.01, -0.02, 0.03], "size": 0.01, "risk": 0.7}],
        "gmms": [
            {"weights": [0.4, 0.6], "means": [[0.0] * 7, [0.1] * 7], "covariances": [[1e-3] * 7] * 2},
        ],
    }
    features = {
        "p_obs": np.float64(p_obs),
        "d_ave": 3.5,
        "is_complex": np.bool_(p_obs > 0.2),
        "hu": np.linspace(-1.0, 1.0, 7),
        "v_b1": np.array([0.0, 0.0, 1.0]),
        "v_b2": [1.0, 0.0, 0.0],
    }
    return doc, features


def _scene(scene_id: str = "orchard-0042", radius: float = 0.012) -> dict:
    return {
        "format": "pickbrain.scene/1",
        "id": scene_id,
        "robot": "panda",
        "start_joints": [0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8],
        "fruit": {"center": [0.55, 0.05, 0.45], "radius": radius},
        "operation_point": [0.567, 0.055, 0.496],
        "target_branch": {"a": [0.585, 0.06, 0.53], "b": [0.55, 0.05, 0.462], "radius": 0.002},
        "main_branch": {"a": [0.60, -0.20, 0.30], "b": [0.58, 0.30, 0.75], "radius": 0.012},
        "obstacles": [{"kind": "sphere", "center": [0.52, 0.08, 0.44], "radius": 0.012}],
    }


# --- schema -----------------------------------------------------------------------------------------------


def test_upgrade_to_head_and_back(db_url, engine):
    assert not migrations_at_head(engine)
    upgrade(db_url)
    assert migrations_at_head(engine)
    assert TABLES <= set(inspect(engine).get_table_names())
    upgrade(db_url)  # already at head: a no-op
    assert migrations_at_head(engine)

    command.downgrade(alembic_config(db_url), "base")
    assert not migrations_at_head(engine)
    assert not TABLES & set(inspect(engine).get_table_names())
    upgrade(db_url)
    assert migrations_at_head(engine)


def test_models_match_migrations(sessions, engine):
    with engine.connect() as conn:
        opts = {"compare_type": True, "compare_server_default": True}
        assert compare_metadata(MigrationContext.configure(conn, opts=opts), Base.metadata) == []


def test_sqlite_pragmas_and_alembic_ini(tmp_path, monkeypatch):
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    monkeypatch.setenv("DATABASE_URL", url)
    cfg = Config(str(REPO_ROOT / "alembic.ini"))
    cfg.attributes["configure_logger"] = False
    command.upgrade(cfg, "head")
    eng = make_engine(url)
    try:
        assert migrations_at_head(eng)
        with eng.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
    finally:
        eng.dispose()


# --- experiences ------------------------------------------------------------------------------------------


def test_experience_round_trip(session):
    doc, features = _experience("exp-1", p_obs=0.3)
    features["d_ave"] = float("inf")
    summary = repo.add_experience(session, doc, features)

    assert summary.id == "exp-1" and summary.robot == "panda" and summary.source_scene_id == "scene-exp-1"
    assert summary.version == 1 and summary.format == "pickbrain.experience/1"
    assert summary.p_obs == pytest.approx(0.3) and summary.d_ave is None and summary.is_complex is True
    assert summary.created_at.tzinfo is not None and summary.created_at.utcoffset().total_seconds() == 0

    assert repo.get_experience(session, "exp-1") == doc
    assert repo.count_experiences(session) == 1
    listed = repo.list_experiences(session)
    assert listed == [summary] and listed[0].created_at.tzinfo == UTC

    (feat,) = list(repo.iter_experience_features(session, "panda"))
    assert feat.id == "exp-1" and feat.source_scene_id == "scene-exp-1" and feat.p_obs == pytest.approx(0.3)
    assert feat.hu == pytest.approx(tuple(np.linspace(-1.0, 1.0, 7)))
    assert feat.v_b1 == (0.0, 0.0, 1.0) and feat.v_b2 == (1.0, 0.0, 0.0)
    assert list(repo.iter_experience_features(session, "ur5")) == []

    with pytest.raises(repo.NotFoundError):
        repo.get_experience(session, "exp-missing")


def test_bad_experience_input_is_rejected(session):
    doc, features = _experience("exp-1")
    with pytest.raises(ValueError, match="hu"):
        repo.add_experience(session, doc, {**features, "hu": [0.0] * 6})
    with pytest.raises(ValueError, match="format"):
        repo.add_experience(session, {**doc, "format": "pickbrain.experience"}, features)
    with pytest.raises(ValueError, match="source_scene_id"):
        repo.add_experience(session, {k: v for k, v in doc.items() if k != "source_scene_id"}, features)
    assert repo.count_experiences(session) == 0


def test_duplicate_id_rejected_and_batch_not_half_written(session):
    repo.add_experience(session, *_experience("exp-1"))

    with pytest.raises(repo.DuplicateError, match="exp-1"):
        repo.add_experience(session, *_experience("exp-1"))
    with pytest.raises(repo.DuplicateError, match="exp-1"):
        repo.add_experiences(session, [_experience("exp-2"), _experience("exp-1")])
    with pytest.raises(repo.DuplicateError, match="exp-3"):
        repo.add_experiences(session, [_experience("exp-3"), _experience("exp-3")])

    assert [s.id for s in repo.list_experiences(session)] == ["exp-1"]


def test_failure_mid_bulk_insert_rolls_back_the_whole_batch(session):
    repo.add_experience(session, *_experience("exp-0"))
    rows_seen: list[int] = []

    def fail_on_b(_mapper, connection, target):
        if target.id == "exp-b":
            # The batch's rows are already in the database, inside the transaction about to fail.
            rows_seen.append(connection.scalar(select(func.count()).select_from(Experience.__table__)))
            raise RuntimeError("disk on fire")

    event.listen(Experience, "after_insert", fail_on_b)
    try:
        with pytest.raises(RuntimeError, match="disk on fire"):
            repo.add_experiences(session, [_experience(i) for i in ("exp-a", "exp-b", "exp-c")])
    finally:
        event.remove(Experience, "after_insert", fail_on_b)

    assert rows_seen and rows_seen[0] >= 3
    assert [s.id for s in repo.list_experiences(session)] == ["exp-0"]
    with pytest.raises(repo.NotFoundError):
        repo.get_experience(session, "exp-a")

    # The session is usable again and the same ids can be stored.
    repo.add_experiences(session, [_experience(i) for i in ("exp-a", "exp-b", "exp-c")])
    assert repo.count_experiences(session) == 4


def test_list_filtering_and_pagination(session):
    panda = [f"exp-p{i}" for i in range(5)]
    repo.add_experiences(session, [_experience(i, "panda") for i in panda])
    repo.add_experiences(session, [_experience(i, "ur5") for i in ("exp-u0", "exp-u1")])

    pages = [repo.list_experiences(session, robot="panda", limit=2, offset=o) for o in (0, 2, 4, 6)]
    assert [[s.id for s in page] for page in pages] == [panda[:2], panda[2:4], panda[4:], []]
    assert {s.robot for s in repo.list_experiences(session, robot="ur5")} == {"ur5"}
    assert len(repo.list_experiences(session, limit=100)) == 7
    assert repo.count_experiences(session, robot="panda") == 5
    assert repo.count_experiences(session, robot="ur5") == 2
    assert repo.count_experiences(session, robot="nobody") == 0
    assert [f.id for f in repo.iter_experience_features(session, "ur5")] == ["exp-u0", "exp-u1"]


def test_delete_keeps_plan_history(session):
    repo.add_experiences(session, [_experience("exp-1"), _experience("exp-2")])
    scene_id = repo.put_scene(session, _scene())
    plan = repo.record_plan(
        session, scene_id=scene_id, robot="panda", planner="augment", success=True, failure=None,
        planning_time_s=0.2, path_length_m=0.21, steps=41, experience_id="exp-1", similarity=0.9,
    )

    repo.delete_experience(session, "exp-1")
    with pytest.raises(repo.NotFoundError):
        repo.get_experience(session, "exp-1")
    with pytest.raises(repo.NotFoundError):
        repo.delete_experience(session, "exp-1")
    assert [s.id for s in repo.list_experiences(session)] == ["exp-2"]

    (kept,) = repo.list_plans(session)
    assert kept.id == plan.id and kept.experience_id is None and kept.similarity == pytest.approx(0.9)


# --- scenes -----------------------------------------------------------------------------------------------


def test_scene_put_is_idempotent(session, engine):
    scene = _scene()
    first = repo.put_scene(session, scene)
    assert repo.put_scene(session, scene) == first
    assert repo.put_scene(session, dict(reversed(list(scene.items())))) == first  # key order is not content
    canonical = json.dumps(scene, sort_keys=True, separators=(",", ":"))
    assert first == hashlib.sha256(canonical.encode()).hexdigest()
    other = repo.put_scene(session, _scene(radius=0.013))
    assert other != first

    assert repo.get_scene(session, first) == scene
    with engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM scenes")).scalar() == 2
    with pytest.raises(repo.NotFoundError):
        repo.get_scene(session, "0" * 64)
    with pytest.raises(ValueError):
        repo.put_scene(session, _scene(radius=float("nan")))


# --- plan history -----------------------------------------------------------------------------------------


def test_plan_history_filters_by_robot_and_outcome(session):
    scene_id = repo.put_scene(session, _scene())
    outcomes = [
        ("panda", None), ("panda", "collision"), ("panda", "timeout"),
        ("panda", "collision"), ("ur5", "collision"), ("ur5", None),
    ]
    recorded = [
        repo.record_plan(
            session, scene_id=scene_id, robot=robot, planner="ompl:rrtconnect", success=failure is None,
            failure=failure, planning_time_s=0.1 * n, timing={"ik": 0.01, "collision": 0.02},
        )
        for n, (robot, failure) in enumerate(outcomes)
    ]
    newest_first = [r.id for r in reversed(recorded)]

    assert [p.id for p in repo.list_plans(session)] == newest_first
    collisions = repo.list_plans(session, robot="panda", outcome="collision")
    assert [p.id for p in collisions] == [recorded[3].id, recorded[1].id]
    assert all(not p.success and p.failure == "collision" for p in collisions)
    (ok,) = repo.list_plans(session, robot="panda", outcome="success")
    assert ok.id == recorded[0].id and ok.success and ok.failure is None
    assert ok.timing == {"ik": 0.01, "collision": 0.02}
    assert ok.created_at.tzinfo is not None and ok.path_length_m is None and ok.steps is None
    assert len(repo.list_plans(session, outcome="collision")) == 3
    assert [p.id for p in repo.list_plans(session, limit=2, offset=1)] == newest_first[1:3]
    assert repo.list_plans(session, robot="panda", outcome="invalid_ik") == []

    with pytest.raises(ValueError):
        repo.record_plan(session, scene_id=scene_id, robot="panda", planner="augment", success=True,
                         failure="collision", planning_time_s=0.1)
    assert len(repo.list_plans(session)) == len(outcomes)


# --- API keys ---------------------------------------------------------------------------------------------


def test_api_key_is_stored_hashed_and_found(session, engine):
    raw = "pb_" + uuid.uuid4().hex
    record = repo.add_api_key(session, "orchard-robot-7", "robot", raw)
    admin = repo.add_api_key(session, "ops", "admin", "pb_admin_" + uuid.uuid4().hex)

    with engine.connect() as conn:
        stored = [tuple(map(str, row)) for row in conn.execute(select(ApiKey.__table__))]
    assert stored and not any(raw in value for row in stored for value in row)
    assert hashlib.sha256(raw.encode()).hexdigest() in {value for row in stored for value in row}

    assert repo.find_api_key(session, raw) == record
    assert record.role == "robot" and record.name == "orchard-robot-7"
    assert repo.find_api_key(session, raw + "x") is None
    assert repo.find_api_key(session, "") is None
    assert admin.role == "admin"

    with pytest.raises(repo.DuplicateError):
        repo.add_api_key(session, "again", "admin", raw)
    with pytest.raises(ValueError):
        repo.add_api_key(session, "root", "superuser", "pb_other")


# --- jobs -------------------------------------------------------------------------------------------------


def test_job_progress_updates(sessions):
    with sessions() as worker, sessions() as poller:
        job = repo.create_job(worker, "import", message="waiting")
        assert (job.status, job.progress, job.message, job.result) == ("queued", 0.0, "waiting", None)
        assert repo.get_job(poller, job.id) == job

        repo.update_job(worker, job.id, status="running", progress=0.5, message="half way")
        seen = repo.get_job(poller, job.id)
        assert (seen.status, seen.progress, seen.message) == ("running", 0.5, "half way")

        done = repo.update_job(worker, job.id, status="done", progress=1.0, result={"imported": 12})
        assert repo.get_job(poller, job.id) == done
        assert done.result == {"imported": 12} and done.message == "half way"
        assert done.created_at.tzinfo is not None and done.updated_at >= done.created_at

        with pytest.raises(ValueError):
            repo.update_job(worker, job.id, progress=1.5)
        with pytest.raises(ValueError):
            repo.update_job(worker, job.id, status="paused")
        with pytest.raises(repo.NotFoundError):
            repo.update_job(worker, "nope", progress=0.1)
        with pytest.raises(repo.NotFoundError):
            repo.get_job(poller, "nope")
        assert repo.get_job(poller, job.id) == done
