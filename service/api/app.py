"""`create_app(settings)`: the FastAPI application. Its lifespan starts the store and the worker pool.

    uvicorn --factory service.api.app:create_app     # or: pickbrain serve
"""
from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI

from service.api import errors
from service.api.metrics import BodyLimitMiddleware, MetricsMiddleware
from service.api.routes import experiences, health, jobs, planning, plans, scenes
from service.api.settings import Settings
from service.api.state import ServiceState

DESCRIPTION = """Planning service for fruit-picking robot arms: the wire contract of `shared/contract/README.md`
(scenes `pickbrain.scene/1`, plan results, `/v1/plan`, `/v1/step`, `/v1/retrieve`, the experience base)
plus scene registration, experience builds as jobs, plan history, rendering, probes and metrics.

Auth: `Authorization: Bearer <api key>`; role `robot` plans and reads, `admin` also writes experiences."""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    state = ServiceState(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await state.start()
        try:
            yield
        finally:
            await state.stop()

    app = FastAPI(title="pickbrain", version=health.VERSION, description=DESCRIPTION, lifespan=lifespan)
    app.state.pb = state
    errors.install(app, settings.retry_after_s)
    for module in (planning, scenes, experiences, jobs, plans, health):
        app.include_router(module.router)
    app.add_middleware(BodyLimitMiddleware, limit=settings.max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)
    return app
