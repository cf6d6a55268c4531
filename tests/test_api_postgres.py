"""Two service processes sharing one PostgreSQL (the fleet's shared brain, 127.0.0.1:5432, database `test`,
a throwaway schema per run): what one replica writes, the other serves at once.

Skips, saying why, when PostgreSQL does not answer.
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

pbc = pytest.importorskip("pickbrain_client")

from pickbrain_client import Client, NotFoundError  # noqa: E402

from service.api.testing import ServiceProcess, cli_command  # noqa: E402
from conftest import postgres_schema  # noqa: E402
from test_api import TINY_EXPLORE, _recorded, experience_doc  # noqa: E402  (tests/ is on sys.path under pytest)

pytestmark = pytest.mark.postgres

FIXTURE = Path(__file__).parent / "fixtures" / "orchard-0042.json"
ROBOT_KEY, ADMIN_KEY = "rk-pg-robot", "ak-pg-admin"


def _cli(*args: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(cli_command("db", *args), env={**os.environ, **env}, capture_output=True, text=True,
                          timeout=120)


@pytest.fixture(scope="module")
def pg_schema():
    with postgres_schema("pb_api") as url:
        yield url


@pytest.fixture(scope="module")
def replicas(pg_schema, tmp_path_factory):
    import torch

    from service.agent.policy import Actor, save_actor

    tmp = tmp_path_factory.mktemp("pg")
    torch.manual_seed(0)
    save_actor(Actor(), tmp / "actor.pt")
    env = {"DATABASE_URL": pg_schema, "PICKBRAIN_POOL_SIZE": "1", "PICKBRAIN_MODEL_PATH": str(tmp / "actor.pt"),
           "PICKBRAIN_API_KEYS": f"robot:{ROBOT_KEY},admin:{ADMIN_KEY}"}
    # A shared database is migrated by `pickbrain db upgrade`, not by the replicas.
    r = _cli("db", "check", env=env)
    assert r.returncode == 1 and "NOT at head" in r.stdout
    assert _cli("db", "upgrade", env=env).returncode == 0
    assert _cli("db", "check", env=env).returncode == 0
    a = ServiceProcess(env, log_path=tmp / "a.log").launch()
    b = ServiceProcess(env, log_path=tmp / "b.log").launch()
    try:
        a.wait()
        b.wait()
        yield a, b
    finally:
        a.stop()
        b.stop()


def _client(svc, key):
    return Client(base_url=svc.url, api_key=key, max_retries=0)


def test_upload_on_one_replica_is_retrieved_on_the_other_at_once(replicas):

    a, b = replicas
    scene = json.loads(FIXTURE.read_text())
    with _client(a, ADMIN_KEY) as admin_a, _client(b, ROBOT_KEY) as robot_b, _client(a, ROBOT_KEY) as robot_a:
        assert robot_b.readyz().ready and robot_a.readyz().ready
        assert robot_b.retrieve(scene, k=3).matches == []  # B has built its (empty) index
        admin_a.upload_experience(experience_doc(scene, "exp-fleet"))
        matches = robot_b.retrieve(scene, k=3).matches
        assert [m.id for m in matches] == ["exp-fleet"] and matches[0].scene_id == scene["id"]
        assert robot_b.get_experience("exp-fleet")["id"] == "exp-fleet"

        with _client(b, ADMIN_KEY) as admin_b:
            admin_b.delete_experience("exp-fleet")
        assert robot_a.retrieve(scene, k=3).matches == []
        with pytest.raises(NotFoundError):
            robot_a.get_experience("exp-fleet")


def test_history_scenes_and_jobs_are_shared(replicas):
    a, b = replicas
    scene = json.loads(FIXTURE.read_text())
    with _client(a, ROBOT_KEY) as robot_a, _client(b, ROBOT_KEY) as robot_b, _client(a, ADMIN_KEY) as admin_a:
        plan = robot_a.plan(scene, planner="original", budget_s=2.0)
        assert _recorded(robot_b, plan).outcome == ("success" if plan.success else plan.failure)
        scene_id = robot_a.register_scene(scene)
        step = robot_b.step(scene["start_joints"], scene_id=scene_id, planner="original")
        assert len(step.joints) == 7

        job = admin_a.build_experience(scene, params=TINY_EXPLORE)
        done = robot_b.wait_job(job.id, timeout_s=60, poll_s=0.3)
        assert done.succeeded, done
        assert done.result["experience_id"] in {m.id for m in robot_b.retrieve(scene, k=5).matches}


def test_unmigrated_database_is_not_ready(pg_schema):
    from service.api.settings import Settings
    from service.api.state import ServiceState

    url = pg_schema.rsplit("%3D", 1)[0] + "%3Dpb_api_no_such_schema"
    state = ServiceState(Settings(database_url=url, pool_size=1))
    try:
        report = state.readiness()
    finally:
        state.engine.dispose()
    assert not report["ready"] and not report["checks"]["migrations"]["ok"]
    assert "pickbrain db upgrade" in report["checks"]["migrations"]["detail"]
