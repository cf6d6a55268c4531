"""The service plans exactly what the benchmark measured: the same scenes planned through `/v1/plan` (a real
`pickbrain serve` over loopback, the SDK, the shipped actor and seed base in a fresh SQLite store) and through
the benchmark harness's own code path (`bench.planners`: `_init_worker` + `run_one`, the shipped actor and
base file), with the same seed and a budget that does not bind, give the same joint paths."""
from __future__ import annotations

from pathlib import Path

import pytest

from pickbrain_client import Client
from service.api.testing import ServiceProcess

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "models" / "actor.pt"
BASE = ROOT / "models" / "experiences.json"
SCENES = [ROOT / "data" / "scenes" / "test-complex" / f"test-complex-{i:04d}.json" for i in (0, 2)]
PLANNERS = ("original", "augment", "auto", "ompl:rrtconnect")
BUDGET_S = 20.0
"""Far above what these plans take (0.1-1 s), so no planner's clock-bound decision binds."""

pytestmark = pytest.mark.skipif(not (MODEL.exists() and BASE.exists() and all(p.exists() for p in SCENES)),
                                reason="needs the shipped actor, seed base and test-complex scenes")


@pytest.fixture(scope="module")
def harness_plans() -> dict:
    import bench.planners as harness
    from service.sim.world import PLANNING

    harness._init_worker(str(SCENES[0]), list(PLANNERS), PLANNING.margin, str(MODEL), str(BASE))
    return {(p.name, name): harness.run_one(str(p), name, BUDGET_S, 0) for p in SCENES for name in PLANNERS}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("parity")
    env = {"DATABASE_URL": f"sqlite:///{tmp / 'pickbrain.db'}", "PICKBRAIN_POOL_SIZE": "1",
           "PICKBRAIN_MODEL_PATH": str(MODEL), "PICKBRAIN_SEED_EXPERIENCES": str(BASE)}
    with ServiceProcess(env, log_path=tmp / "service.log", cwd=ROOT) as svc:
        yield svc


def test_api_plans_what_the_harness_measured(service, harness_plans):
    import json

    with Client(base_url=service.url, max_retries=0) as client:
        for path in SCENES:
            scene = json.loads(path.read_text())
            for name in PLANNERS:
                rec = harness_plans[(path.name, name)]
                assert rec["error"] is None, rec["error"]
                served = client.plan(scene, planner=name, budget_s=BUDGET_S, seed=0)
                bench = rec["plan"]
                assert served.joint_path == bench["joint_path"], f"{path.name} {name}"
                assert served.success == rec["check"]["success"]
                assert served.details["margin_m"] == bench["details"]["margin_m"] == rec["margin_m"]
                if name == "auto":  # its sampler stage improves for a time, so these scenes end before it
                    assert served.details["stage"] == bench["details"]["stage"] in ("augment", "demonstration")
                if name == "augment":
                    assert served.experience.id == bench["experience"]["id"]
                    assert served.experience.similarity == pytest.approx(bench["experience"]["similarity"], abs=1e-6)
