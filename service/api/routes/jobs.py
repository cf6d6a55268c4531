"""GET /v1/jobs/{id}: progress of a background job (any replica answers: jobs live in the store)."""
from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.api.deps import RobotAuth, SessionDep
from service.api.schemas import Job
from service.store import repository as repo

router = APIRouter(tags=["jobs"], dependencies=[RobotAuth])


@router.get("/v1/jobs/{job_id}", response_model=Job, summary="A background job's status and progress")
def get_job(job_id: str, session: SessionDep) -> Any:
    return repo.get_job(session, job_id).__dict__
