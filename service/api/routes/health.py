"""Probes and metrics (no auth): GET /healthz (the process answers), GET /readyz (database reachable,
migrations at head, worker pool warm, actor loaded; 503 when not ready), GET /metrics (Prometheus)."""
from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response

from service.api.deps import StateDep
from service.api.schemas import Health, Ready

router = APIRouter(tags=["health"])


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pickbrain")
    except PackageNotFoundError:
        return "0+unknown"


VERSION = _version()


@router.get("/healthz", response_model=Health)
async def healthz() -> Any:
    return {"status": "ok", "version": VERSION}


@router.get("/readyz", response_model=Ready, responses={503: {"model": Ready, "description": "Not ready"}})
async def readyz(state: StateDep) -> Any:
    report = await run_in_threadpool(state.readiness)
    return JSONResponse(report, status_code=200 if report["ready"] else 503)


@router.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}})
async def metrics(state: StateDep) -> Response:
    return Response(state.metrics.latest(), media_type=state.metrics.content_type)
