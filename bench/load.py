"""Load on the HTTP service: N concurrent SDK clients running /v1/step loops, then /v1/plan calls.

    python -m bench.load                          # starts its own service (temporary SQLite, all cores)
    python -m bench.load --url http://host:8000 --api-key KEY
    python -m bench.load --clients 1 4 16 --duration 10 --step-planner original --plan-planner ompl:rrtconnect

Each client is a `pickbrain_client.AsyncClient` (no retries: a 503 "queue full" is counted, and the client
waits the server's Retry-After before its next call). A step loop registers the scene once, then sends the
joints the previous step answered, starting again from `start_joints` when a step says `done` or after
`--episode` steps, as a robot controller would. Latency is per successful request, measured by the client
(which shares the machine with the service: on a loaded machine it includes the client's own scheduling
delays); "server" columns are the service's own `timing.total` of each answer (arrival of the request to
the worker's answer, or to the API's own timeout answer). Prints a table and writes runs/bench/load.json
(with the load average before and after).

Without `--url` the service gets an actor from `--model` (default models/actor.pt); if that file does not
exist, an untrained actor of the shipped architecture is written to a temporary directory: the per-step
cost of the network is the same, the motions are not a trained agent's.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from pickbrain_client import AsyncClient, ServiceUnavailableError
from pickbrain_client._base_client import parse_retry_after

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "orchard-0042.json"
OUT = ROOT / "runs" / "bench" / "load.json"


def _percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, round(q / 100 * (len(xs) - 1))))
    return xs[k]


class Tally:
    def __init__(self) -> None:
        self.latencies: list[float] = []
        self.server: list[float] = []
        """The service's own `timing.total`: arrival to answer, without the client's side of the wire."""
        self.rejected = 0
        self.errors: dict[str, int] = {}
        self.outcomes: dict[str, int] = {}

    def error(self, exc: Exception) -> None:
        name = type(exc).__name__
        self.errors[name] = self.errors.get(name, 0) + 1


async def _wait_retry(exc: ServiceUnavailableError) -> None:
    ra = parse_retry_after(exc.response.headers) if exc.response is not None else None
    await asyncio.sleep(min(ra if ra is not None else 0.5, 5.0))


async def step_client(url: str, key: str | None, scene: dict, planner: str, stop_at: float, episode: int,
                      tally: Tally, seed: int) -> None:
    async with AsyncClient(base_url=url, api_key=key, max_retries=0, timeout=60) as c:
        scene_id = None
        while scene_id is None:
            try:
                scene_id = await c.register_scene(scene)
            except ServiceUnavailableError as exc:  # registration checks the start on a worker too
                tally.rejected += 1
                await _wait_retry(exc)
        joints, n = list(scene["start_joints"]), 0
        while time.monotonic() < stop_at:
            t = time.perf_counter()
            try:
                r = await c.step(joints, scene_id=scene_id, planner=planner, seed=seed)
            except ServiceUnavailableError as exc:
                tally.rejected += 1
                await _wait_retry(exc)
                continue
            except Exception as exc:
                tally.error(exc)
                await asyncio.sleep(0.1)
                continue
            tally.latencies.append(time.perf_counter() - t)
            tally.server.append(float(r.model_extra.get("timing", {}).get("total", float("nan"))))
            n += 1
            if r.done or n >= episode:
                tally.outcomes["success" if r.success else "episode_end"] = tally.outcomes.get(
                    "success" if r.success else "episode_end", 0) + 1
                joints, n = list(scene["start_joints"]), 0
            else:
                joints = r.joints


async def plan_client(url: str, key: str | None, scene: dict, planner: str, budget: float, stop_at: float,
                      tally: Tally, seed: int) -> None:
    async with AsyncClient(base_url=url, api_key=key, max_retries=0, timeout=budget + 60) as c:
        i = 0
        while time.monotonic() < stop_at:
            t = time.perf_counter()
            try:
                r = await c.plan(scene, planner=planner, budget_s=budget, seed=seed * 1000 + i)
            except ServiceUnavailableError as exc:
                tally.rejected += 1
                await _wait_retry(exc)
                continue
            except Exception as exc:
                tally.error(exc)
                await asyncio.sleep(0.1)
                continue
            i += 1
            tally.latencies.append(time.perf_counter() - t)
            tally.server.append(float(r.model_extra.get("timing", {}).get("total", float("nan"))))
            key_ = "success" if r.success else (r.failure or "failure")
            tally.outcomes[key_] = tally.outcomes.get(key_, 0) + 1


async def scenario(kind: str, n: int, args, url: str, scene: dict) -> dict:
    tally = Tally()
    t0 = time.monotonic()
    stop_at = t0 + args.duration
    if kind == "step":
        jobs = [step_client(url, args.api_key, scene, args.step_planner, stop_at, args.episode, tally, i)
                for i in range(n)]
    else:
        jobs = [plan_client(url, args.api_key, scene, args.plan_planner, args.budget, stop_at, tally, i)
                for i in range(n)]
    await asyncio.gather(*jobs)
    wall = time.monotonic() - t0
    lat = tally.latencies
    return {"route": f"/v1/{kind}", "planner": args.step_planner if kind == "step" else args.plan_planner,
            "clients": n, "requests": len(lat), "rejected_503": tally.rejected, "errors": tally.errors,
            "wall_s": round(wall, 2), "throughput_rps": round(len(lat) / wall, 2),
            "p50_ms": round(1000 * _percentile(lat, 50), 1), "p99_ms": round(1000 * _percentile(lat, 99), 1),
            "server_p50_ms": round(1000 * _percentile(tally.server, 50), 1),
            "server_p99_ms": round(1000 * _percentile(tally.server, 99), 1),
            "mean_ms": round(1000 * statistics.fmean(lat), 1) if lat else None, "outcomes": tally.outcomes}


def _own_service(args):
    from service.api.testing import ServiceProcess

    tmp = Path(tempfile.mkdtemp(prefix="pickbrain-load-"))
    model = Path(args.model)
    note = f"actor {model}"
    if not model.exists():
        import torch

        from service.agent.observation import obs_dim
        from service.agent.policy import Actor, save_actor

        torch.manual_seed(0)
        model = tmp / "actor.pt"
        save_actor(Actor(obs_dim("approach"), obs_extension="approach"), model,
                   extra={"note": "untrained, for bench.load"})
        note = "untrained actor (models/actor.pt missing)"
    env = {"DATABASE_URL": f"sqlite:///{tmp / 'load.db'}", "PICKBRAIN_MODEL_PATH": str(model),
           "PICKBRAIN_SEED_EXPERIENCES": str(tmp / "none.json"), "PICKBRAIN_API_KEYS": ""}
    if args.pool_size:
        env["PICKBRAIN_POOL_SIZE"] = str(args.pool_size)
    if args.queue_limit:
        env["PICKBRAIN_QUEUE_LIMIT"] = str(args.queue_limit)
    return ServiceProcess(env, log_path=tmp / "service.log").start(), note


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", help="a running service (default: start one)")
    ap.add_argument("--api-key", default=os.environ.get("PICKBRAIN_API_KEY"))
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per scenario")
    ap.add_argument("--step-planner", default="original")
    ap.add_argument("--plan-planner", default="ompl:rrtconnect")
    ap.add_argument("--budget", type=float, default=1.0, help="budget_s of each plan")
    ap.add_argument("--episode", type=int, default=50, help="steps before a step loop starts over")
    ap.add_argument("--scene", default=str(FIXTURE))
    ap.add_argument("--model", default=str(ROOT / "models" / "actor.pt"))
    ap.add_argument("--pool-size", type=int, default=0, help="own service: workers (default: cores)")
    ap.add_argument("--queue-limit", type=int, default=0, help="own service: queue limit (default: 4 x workers)")
    ap.add_argument("--only", choices=["step", "plan"], help="run one of the two workloads")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()

    scene = json.loads(Path(args.scene).read_text())
    load_before = os.getloadavg()
    svc, note = (None, "external service") if args.url else _own_service(args)
    url = args.url or svc.url
    rows = []
    try:
        for kind in ("step", "plan"):
            if args.only and kind != args.only:
                continue
            for n in args.clients:
                row = asyncio.run(scenario(kind, n, args, url, scene))
                rows.append(row)
                print(f"  {row['route']:<9} clients={n:<3} {row['throughput_rps']:>7} req/s  "
                      f"p50 {row['p50_ms']} ms  p99 {row['p99_ms']} ms  503s {row['rejected_503']}", flush=True)
    finally:
        if svc is not None:
            svc.stop()

    print()
    print("| route | planner | clients | requests | throughput (req/s) | p50 (ms) | p99 (ms) | server p50 (ms) "
          "| server p99 (ms) | 503 | errors |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in rows:
        errs = ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "-"
        print(f"| {r['route']} | {r['planner']} | {r['clients']} | {r['requests']} | {r['throughput_rps']} | "
              f"{r['p50_ms']} | {r['p99_ms']} | {r['server_p50_ms']} | {r['server_p99_ms']} | "
              f"{r['rejected_503']} | {errs} |")
    meta = {"machine": platform.platform(), "cpus": os.cpu_count(), "service": note, "url": url,
            "loadavg_before": [round(x, 2) for x in load_before],
            "loadavg_after": [round(x, 2) for x in os.getloadavg()],
            "duration_s": args.duration, "budget_s": args.budget, "pool_size": args.pool_size or "cores",
            "scene": Path(args.scene).name}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(f"\nwrote {args.out} ({note}; load average {meta['loadavg_before'][0]} before, "
          f"{meta['loadavg_after'][0]} after, {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
