"""Reads and writes of the store, plain data in and out.

Every write function owns its transaction: it commits on success and rolls the session back on any error,
so an experience (or a batch of them) is stored completely or not at all. Callers use one session per
request or job and never hold ORM objects.
"""
from __future__ import annotations

import hashlib
import hmac
import math
import uuid
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, computed_field
from sqlalchemy import delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.scene.models import scene_digest
from service.store.models import (
    API_KEY_ROLES,
    ID_LENGTH,
    JOB_STATUSES,
    ApiKey,
    Experience,
    Job,
    Plan,
    Scene,
)

# Keeps `IN (...)` lists under SQLite's and PostgreSQL's bound-parameter limits on large uploads.
_IN_CHUNK = 500


class StoreError(Exception):
    pass


class DuplicateError(StoreError):
    pass


class NotFoundError(StoreError):
    pass


@dataclass(frozen=True)
class ExperienceSummary:
    id: str
    robot: str
    version: int
    format: str
    source_scene_id: str
    p_obs: float
    d_ave: float | None
    is_complex: bool
    created_at: datetime


@dataclass(frozen=True)
class ExperienceFeatures:
    """What the in-memory retrieval index needs of one experience."""

    id: str
    source_scene_id: str
    p_obs: float
    hu: tuple[float, ...]
    v_b1: tuple[float, ...]
    v_b2: tuple[float, ...]


class PlanRecord(BaseModel):
    """One plan of the history: what the store keeps and what `GET /v1/plans` answers (one definition)."""

    model_config = ConfigDict(frozen=True)

    id: str
    scene_id: str
    robot: str
    planner: str
    success: bool
    failure: str | None
    experience_id: str | None
    similarity: float | None
    path_length_m: float | None
    planning_time_s: float
    steps: int | None
    timing: dict[str, Any]
    created_at: datetime

    @computed_field(description="'success' or the failure.")
    @property
    def outcome(self) -> str:
        return "success" if self.success else str(self.failure)


@dataclass(frozen=True)
class ApiKeyRecord:
    id: str
    name: str
    role: str
    created_at: datetime


@dataclass(frozen=True)
class JobRecord:
    id: str
    kind: str
    status: str
    progress: float
    message: str
    result: dict[str, Any] | None
    created_at: datetime
    updated_at: datetime


@contextmanager
def _transaction(session: Session) -> Iterator[None]:
    try:
        yield
        session.commit()
    except BaseException:
        session.rollback()
        raise


def _utc(value: datetime) -> datetime:
    # SQLite returns the naive UTC value it was given; PostgreSQL returns the session's zone.
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _new_id() -> str:
    return uuid.uuid4().hex


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _floats(name: str, values: Iterable[Any], length: int) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != length or not all(math.isfinite(v) for v in out):
        raise ValueError(f"feature {name!r}: expected {length} finite numbers, got {out}")
    return out


# --- experiences ------------------------------------------------------------------------------------------


def _format_version(fmt: str) -> int:
    """`pickbrain.experience/2` -> 2: the column lets a later migration find documents of an old format."""
    _, sep, tail = fmt.rpartition("/")
    if not sep or not tail.isdigit():
        raise ValueError(f"experience format {fmt!r} does not end in '/<version>'")
    return int(tail)


def _need(mapping: Mapping[str, Any], key: str, what: str) -> Any:
    if key not in mapping:
        raise ValueError(f"{what} lacks {key!r}")
    return mapping[key]


def _experience_row(doc: dict[str, Any], features: Mapping[str, Any]) -> Experience:
    exp_id = _need(doc, "id", "experience document")
    if not isinstance(exp_id, str) or not 1 <= len(exp_id) <= ID_LENGTH:
        raise ValueError(f"experience id must be a string of 1 to {ID_LENGTH} characters, got {exp_id!r}")
    fmt = _need(doc, "format", "experience document")
    d_ave = _need(features, "d_ave", "features")
    return Experience(
        id=exp_id,
        robot=_need(doc, "robot", "experience document"),
        version=_format_version(fmt),
        format=fmt,
        source_scene_id=_need(doc, "source_scene_id", "experience document"),
        p_obs=_floats("p_obs", [_need(features, "p_obs", "features")], 1)[0],
        # d_ave is infinite for a scene with no obstacle cells; JSON and the column keep that as null.
        d_ave=float(d_ave) if d_ave is not None and math.isfinite(d_ave) else None,
        is_complex=bool(_need(features, "is_complex", "features")),
        hu=_floats("hu", _need(features, "hu", "features"), 7),
        v_b1=_floats("v_b1", _need(features, "v_b1", "features"), 3),
        v_b2=_floats("v_b2", _need(features, "v_b2", "features"), 3),
        payload=doc,
    )


def _existing_experience_ids(session: Session, ids: Sequence[str]) -> list[str]:
    found: list[str] = []
    for start in range(0, len(ids), _IN_CHUNK):
        chunk = ids[start : start + _IN_CHUNK]
        found += session.scalars(select(Experience.id).where(Experience.id.in_(chunk))).all()
    return sorted(found)


def _summary(row: Any) -> ExperienceSummary:
    return ExperienceSummary(
        id=row.id,
        robot=row.robot,
        version=row.version,
        format=row.format,
        source_scene_id=row.source_scene_id,
        p_obs=row.p_obs,
        d_ave=row.d_ave,
        is_complex=row.is_complex,
        created_at=_utc(row.created_at),
    )


def add_experiences(
    session: Session, items: Iterable[tuple[dict[str, Any], Mapping[str, Any]]]
) -> list[ExperienceSummary]:
    """Store (document, features) pairs in one transaction: all of them or, on any error, none.

    `document` is the whole versioned experience (`id`, `robot`, `format` ending in `/<version>`,
    `source_scene_id`, risk cells, GMMs, ...), kept as given. `features` holds `p_obs`, `d_ave`,
    `is_complex`, `hu` (7), `v_b1` (3), `v_b2` (3) of the source scene; NumPy values are accepted.
    Raises DuplicateError if an id is already stored or repeats within the batch, ValueError on bad input.
    """
    rows = [_experience_row(doc, features) for doc, features in items]
    ids = [row.id for row in rows]
    repeated = sorted(i for i, n in Counter(ids).items() if n > 1)
    if repeated:
        raise DuplicateError(f"experience ids repeated within the batch: {repeated}")
    with _transaction(session):
        existing = _existing_experience_ids(session, ids)
        if existing:
            raise DuplicateError(f"experience ids already stored: {existing}")
        session.add_all(rows)
        try:
            session.flush()
        except IntegrityError as exc:
            # A concurrent writer stored one of these ids between the check and the insert.
            raise DuplicateError(f"experience ids already stored (concurrent write): {exc.orig}") from exc
        summaries = [_summary(row) for row in rows]
    return summaries


def add_experience(session: Session, doc: dict[str, Any], features: Mapping[str, Any]) -> ExperienceSummary:
    return add_experiences(session, [(doc, features)])[0]


def get_experience(session: Session, experience_id: str) -> dict[str, Any]:
    """The experience document exactly as it was stored."""
    payload = session.scalar(select(Experience.payload).where(Experience.id == experience_id))
    if payload is None:
        raise NotFoundError(f"experience {experience_id!r} not found")
    return payload


_SUMMARY_COLUMNS = (
    Experience.id,
    Experience.robot,
    Experience.version,
    Experience.format,
    Experience.source_scene_id,
    Experience.p_obs,
    Experience.d_ave,
    Experience.is_complex,
    Experience.created_at,
)


def get_experience_summary(session: Session, experience_id: str) -> ExperienceSummary:
    row = session.execute(select(*_SUMMARY_COLUMNS).where(Experience.id == experience_id)).first()
    if row is None:
        raise NotFoundError(f"experience {experience_id!r} not found")
    return _summary(row)


def list_experiences(
    session: Session, robot: str | None = None, limit: int = 100, offset: int = 0
) -> list[ExperienceSummary]:
    """Oldest first; documents are left out (fetch one with get_experience)."""
    stmt = (
        select(*_SUMMARY_COLUMNS)
        .order_by(Experience.created_at, Experience.id)
        .limit(limit)
        .offset(offset)
    )
    if robot is not None:
        stmt = stmt.where(Experience.robot == robot)
    return [_summary(row) for row in session.execute(stmt)]


def count_experiences(session: Session, robot: str | None = None) -> int:
    stmt = select(func.count()).select_from(Experience)
    if robot is not None:
        stmt = stmt.where(Experience.robot == robot)
    return session.scalar(stmt) or 0


def delete_experience(session: Session, experience_id: str) -> None:
    """Plans that used the experience keep their history with `experience_id` set to null."""
    with _transaction(session):
        deleted = session.execute(delete(Experience).where(Experience.id == experience_id)).rowcount
        if not deleted:
            raise NotFoundError(f"experience {experience_id!r} not found")


def iter_experience_features(session: Session, robot: str) -> Iterator[ExperienceFeatures]:
    """Streams the features of every experience of `robot`, without loading the documents."""
    stmt = (
        select(
            Experience.id,
            Experience.source_scene_id,
            Experience.p_obs,
            Experience.hu,
            Experience.v_b1,
            Experience.v_b2,
        )
        .where(Experience.robot == robot)
        .order_by(Experience.created_at, Experience.id)
    )
    for row in session.execute(stmt).yield_per(1000):
        yield ExperienceFeatures(
            id=row.id,
            source_scene_id=row.source_scene_id,
            p_obs=row.p_obs,
            hu=tuple(row.hu),
            v_b1=tuple(row.v_b1),
            v_b2=tuple(row.v_b2),
        )


# --- scenes -----------------------------------------------------------------------------------------------


def put_scene(session: Session, scene: dict[str, Any]) -> str:
    """Stores the scene unless the same content is stored already; returns its content id."""
    scene_id = scene_digest(scene)
    try:
        with _transaction(session):
            if session.get(Scene, scene_id) is None:
                session.add(Scene(id=scene_id, scene=scene))
    except IntegrityError:
        # Another writer stored the same content first, which is the outcome asked for.
        pass
    return scene_id


def get_scene(session: Session, scene_id: str) -> dict[str, Any]:
    scene = session.scalar(select(Scene.scene).where(Scene.id == scene_id))
    if scene is None:
        raise NotFoundError(f"scene {scene_id!r} not found")
    return scene


# --- plan history -----------------------------------------------------------------------------------------


def _plan_record(row: Plan) -> PlanRecord:
    return PlanRecord(
        id=row.id,
        scene_id=row.scene_id,
        robot=row.robot,
        planner=row.planner,
        success=row.success,
        failure=row.failure,
        experience_id=row.experience_id,
        similarity=row.similarity,
        path_length_m=row.path_length_m,
        planning_time_s=row.planning_time_s,
        steps=row.steps,
        timing=row.timing,
        created_at=_utc(row.created_at),
    )


def record_plan(
    session: Session,
    *,
    scene_id: str,
    robot: str,
    planner: str,
    success: bool,
    failure: str | None,
    planning_time_s: float,
    path_length_m: float | None = None,
    steps: int | None = None,
    experience_id: str | None = None,
    similarity: float | None = None,
    timing: dict[str, float] | None = None,
) -> PlanRecord:
    """`scene_id` is a content id from put_scene; `failure` is null exactly when `success`."""
    if success != (failure is None):
        raise ValueError(f"success={success} contradicts failure={failure!r}")
    row = Plan(
        id=_new_id(),
        scene_id=scene_id,
        robot=robot,
        planner=planner,
        success=success,
        failure=failure,
        experience_id=experience_id,
        similarity=similarity,
        path_length_m=path_length_m,
        planning_time_s=planning_time_s,
        steps=steps,
        timing=dict(timing or {}),
    )
    with _transaction(session):
        session.add(row)
        session.flush()
        record = _plan_record(row)
    return record


def list_plans(
    session: Session,
    robot: str | None = None,
    outcome: str | None = None,
    limit: int = 100,
    offset: int = 0,
) -> list[PlanRecord]:
    """Newest first. `outcome` is 'success' or a failure name ('collision', 'timeout', ...)."""
    # populate_existing: a plan already in this session's identity map may predate its experience's deletion.
    stmt = (
        select(Plan)
        .execution_options(populate_existing=True)
        .order_by(Plan.created_at.desc(), Plan.id.desc())
        .limit(limit)
        .offset(offset)
    )
    if robot is not None:
        stmt = stmt.where(Plan.robot == robot)
    if outcome == "success":
        stmt = stmt.where(Plan.success.is_(True))
    elif outcome is not None:
        stmt = stmt.where(Plan.success.is_(False), Plan.failure == outcome)
    return [_plan_record(row) for row in session.scalars(stmt)]


# --- API keys ---------------------------------------------------------------------------------------------


def _api_key_record(row: ApiKey) -> ApiKeyRecord:
    return ApiKeyRecord(id=row.id, name=row.name, role=row.role, created_at=_utc(row.created_at))


def add_api_key(session: Session, name: str, role: str, key: str) -> ApiKeyRecord:
    """Stores only the key's sha256; the caller shows the key once and never gets it back from here."""
    if role not in API_KEY_ROLES:
        raise ValueError(f"role must be one of {API_KEY_ROLES}, got {role!r}")
    if not key:
        raise ValueError("empty API key")
    key_hash = _sha256(key)
    with _transaction(session):
        if session.scalar(select(ApiKey.id).where(ApiKey.key_hash == key_hash)) is not None:
            raise DuplicateError("this API key is already registered")
        row = ApiKey(id=_new_id(), name=name, role=role, key_hash=key_hash)
        session.add(row)
        session.flush()
        record = _api_key_record(row)
    return record


def find_api_key(session: Session, key: str) -> ApiKeyRecord | None:
    """The key's record, or None. Keys are few, so every stored hash is compared in constant time
    rather than letting an indexed equality lookup's timing depend on the presented key."""
    presented = _sha256(key).encode("ascii")
    match: ApiKey | None = None
    for row in session.scalars(select(ApiKey)):
        if hmac.compare_digest(presented, row.key_hash.encode("ascii")):
            match = row
    return _api_key_record(match) if match is not None else None


# --- jobs -------------------------------------------------------------------------------------------------


def _job_record(row: Job) -> JobRecord:
    return JobRecord(
        id=row.id,
        kind=row.kind,
        status=row.status,
        progress=row.progress,
        message=row.message,
        result=row.result,
        created_at=_utc(row.created_at),
        updated_at=_utc(row.updated_at),
    )


def create_job(
    session: Session, kind: str, message: str = "", *, owner: str | None = None,
    lease_expires_at: datetime | None = None,
) -> JobRecord:
    """A queued job; with `owner` and `lease_expires_at` the job is failed by `expire_jobs` unless its owner
    renews the lease in time (`renew_job_leases`)."""
    row = Job(id=_new_id(), kind=kind, status="queued", progress=0.0, message=message, owner=owner,
              lease_expires_at=lease_expires_at)
    with _transaction(session):
        session.add(row)
        session.flush()
        record = _job_record(row)
    return record


def update_job(
    session: Session,
    job_id: str,
    *,
    status: str | None = None,
    progress: float | None = None,
    message: str | None = None,
    result: dict[str, Any] | None = None,
) -> JobRecord:
    """Changes only the fields given; each call commits, so pollers see progress as it happens."""
    if status is not None and status not in JOB_STATUSES:
        raise ValueError(f"status must be one of {JOB_STATUSES}, got {status!r}")
    if progress is not None and not 0.0 <= progress <= 1.0:
        raise ValueError(f"progress must lie in [0, 1], got {progress}")
    with _transaction(session):
        row = session.get(Job, job_id, populate_existing=True)
        if row is None:
            raise NotFoundError(f"job {job_id!r} not found")
        if status is not None:
            row.status = status
        if progress is not None:
            row.progress = float(progress)
        if message is not None:
            row.message = message
        if result is not None:
            row.result = result
        session.flush()
        record = _job_record(row)
    return record


def get_job(session: Session, job_id: str) -> JobRecord:
    # A poller's session keeps the job in its identity map; progress is written by another session.
    row = session.get(Job, job_id, populate_existing=True)
    if row is None:
        raise NotFoundError(f"job {job_id!r} not found")
    return _job_record(row)


_LIVE_JOB = ("queued", "running")


def renew_job_leases(session: Session, owner: str, job_ids: Sequence[str], until: datetime) -> int:
    """Extend the leases of `owner`'s live jobs among `job_ids` to `until`; how many were renewed (a job
    expired in the meantime stays failed)."""
    if not job_ids:
        return 0
    with _transaction(session):
        # updated_at is left alone: it says when the job last changed, not when its owner last checked in.
        renewed = session.execute(
            update(Job)
            .where(Job.id.in_(list(job_ids)), Job.owner == owner, Job.status.in_(_LIVE_JOB))
            .values(lease_expires_at=until, updated_at=Job.updated_at)
            .execution_options(synchronize_session=False)
        ).rowcount
    return renewed


def expire_jobs(session: Session, now: datetime) -> list[str]:
    """Fail every queued or running job whose lease lapsed before `now` (the replica running it stopped
    renewing it: it died or lost the database for longer than the lease); their ids."""
    with _transaction(session):
        stale = session.scalars(
            select(Job.id).where(Job.status.in_(_LIVE_JOB), Job.lease_expires_at < now)
        ).all()
        if stale:
            session.execute(
                update(Job)
                .where(Job.id.in_(stale), Job.status.in_(_LIVE_JOB), Job.lease_expires_at < now)
                .values(status="failed", lease_expires_at=None,
                        message="the replica running this job stopped (its lease lapsed); submit the build again")
                .execution_options(synchronize_session=False)
            )
    return list(stale)
