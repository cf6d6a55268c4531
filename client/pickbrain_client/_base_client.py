"""What the sync and async clients share: configuration, request building, retry policy, error mapping.

Only the I/O loop differs between :class:`~pickbrain_client.Client` and
:class:`~pickbrain_client.AsyncClient`; every decision (what to retry, how long to wait, which exception
to raise, how to parse a body) is made here, by plain functions that tests can call directly.
"""
from __future__ import annotations

import email.utils
import logging
import os
import random
import time
from collections.abc import Mapping
from typing import Any, TypeVar, Union
from urllib.parse import quote

import httpx
import pydantic

from ._exceptions import (
    APIConnectionError,
    APIResponseValidationError,
    APIStatusError,
    APITimeoutError,
    format_detail,
    status_error_class,
)
from ._version import __version__
from .types import PlanLike, SceneLike

log = logging.getLogger("pickbrain_client")

ENV_BASE_URL = "PICKBRAIN_URL"
ENV_API_KEY = "PICKBRAIN_API_KEY"
DEFAULT_BASE_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)  # read/write/pool 30 s, connect 5 s
DEFAULT_MAX_RETRIES = 2
INITIAL_RETRY_DELAY = 0.5  # seconds, doubled each retry
MAX_RETRY_DELAY = 8.0  # cap on the computed backoff
MAX_RETRY_AFTER = 60.0  # cap on a server-sent Retry-After
RETRY_STATUSES = frozenset({408, 429})  # plus every 5xx
RETRY_COUNT_HEADER = "x-pickbrain-retry-count"
PLAN_READ_MARGIN_S = 10.0  # plan(): read timeout is at least budget_s + this

TimeoutLike = Union[float, httpx.Timeout, None]
M = TypeVar("M", bound=pydantic.BaseModel)


class _NotGiven:
    """Sentinel for 'argument not passed' (``None`` means 'no timeout' for httpx)."""

    _instance: "_NotGiven | None" = None

    def __new__(cls) -> "_NotGiven":
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __bool__(self) -> bool:
        return False

    def __repr__(self) -> str:
        return "NOT_GIVEN"


NOT_GIVEN: Any = _NotGiven()


# --------------------------------------------------------------------------- pure helpers
def to_timeout(t: TimeoutLike) -> httpx.Timeout:
    if isinstance(t, httpx.Timeout):
        return t
    return httpx.Timeout(t)


def scene_payload(scene: SceneLike) -> dict[str, Any]:
    """A scene as JSON: a :class:`Scene` model is dumped (extras kept), a mapping is sent unchanged."""
    if isinstance(scene, pydantic.BaseModel):
        return scene.model_dump(mode="json", exclude_none=True)
    if isinstance(scene, Mapping):
        return dict(scene)
    raise TypeError(f"scene must be a Scene or a mapping, not {type(scene).__name__}")


def plan_payload(plan: PlanLike) -> dict[str, Any]:
    if isinstance(plan, pydantic.BaseModel):
        return plan.model_dump(mode="json", exclude_none=True)
    if isinstance(plan, Mapping):
        return dict(plan)
    raise TypeError(f"plan must be a PlanResult or a mapping, not {type(plan).__name__}")


def path_segment(value: str) -> str:
    """Percent-encode one path segment (an id may contain any character)."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"expected a non-empty string id, got {value!r}")
    return quote(value, safe="")


def parse_retry_after(headers: Mapping[str, str], *, now: float | None = None) -> float | None:
    """Seconds the server asked us to wait, from ``retry-after-ms`` or ``Retry-After``.

    ``Retry-After`` may be delay-seconds (``"2"``, ``"0.5"``) or an HTTP date; a date in the past gives 0.
    Returns None when absent or unparseable.
    """
    ms = headers.get("retry-after-ms")
    if ms is not None:
        try:
            v = float(ms) / 1000.0
            if v >= 0 and v == v:
                return v
        except ValueError:
            pass
    ra = headers.get("retry-after")
    if ra is None:
        return None
    ra = ra.strip()
    try:
        v = float(ra)
        return v if v >= 0 and v == v and v != float("inf") else None
    except ValueError:
        pass
    try:
        dt = email.utils.parsedate_to_datetime(ra)
    except (TypeError, ValueError, IndexError):
        return None
    if dt is None:
        return None
    now = time.time() if now is None else now
    return max(0.0, dt.timestamp() - now)


def should_retry_status(status_code: int) -> bool:
    return status_code in RETRY_STATUSES or status_code >= 500


def backoff_delay(
    retries_taken: int,
    *,
    initial: float = INITIAL_RETRY_DELAY,
    maximum: float = MAX_RETRY_DELAY,
    rng: random.Random | None = None,
) -> float:
    """Jittered exponential backoff: ``min(initial * 2**n, maximum)`` scaled by a factor in (0.75, 1]."""
    base = min(initial * (2.0**retries_taken), maximum)
    jitter = 1.0 - 0.25 * (rng.random() if rng is not None else random.random())
    return max(0.0, base * jitter)


def error_from_response(response: httpx.Response) -> APIStatusError:
    """The exception for a 4xx/5xx response; its message carries the server's ``detail``."""
    try:
        body: Any = response.json()
    except (ValueError, UnicodeDecodeError):
        body = response.text or None
    if isinstance(body, dict) and "detail" in body:
        detail = format_detail(body["detail"])
    elif isinstance(body, dict) and "message" in body:
        detail = str(body["message"])
    elif body:
        detail = str(body)[:500]
    else:
        detail = response.reason_phrase or "no body"
    cls = status_error_class(response.status_code)
    return cls(f"Error code: {response.status_code} - {detail}", body=body, response=response)


def parse_model(model: type[M], response: httpx.Response) -> M:
    try:
        data = response.json()
    except (ValueError, UnicodeDecodeError) as e:
        raise APIResponseValidationError(
            f"expected a JSON body from {response.request.method} {response.request.url.path}, got "
            f"{response.headers.get('content-type', 'no content type')}",
            response=response,
            body=response.text,
        ) from e
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as e:
        raise APIResponseValidationError(
            f"response of {response.request.method} {response.request.url.path} does not match "
            f"{model.__name__}: {e}",
            response=response,
            body=data,
        ) from e


# --------------------------------------------------------------------------- the shared base
class _BaseClient:
    """Configuration and policy shared by :class:`Client` and :class:`AsyncClient`."""

    base_url: str
    api_key: str | None
    timeout: httpx.Timeout
    max_retries: int

    def __init__(
        self,
        *,
        base_url: str | None = None,
        api_key: str | None = None,
        timeout: TimeoutLike = NOT_GIVEN,
        max_retries: int = DEFAULT_MAX_RETRIES,
        default_headers: Mapping[str, str] | None = None,
        initial_retry_delay: float = INITIAL_RETRY_DELAY,
        max_retry_delay: float = MAX_RETRY_DELAY,
        max_retry_after: float = MAX_RETRY_AFTER,
    ) -> None:
        if base_url is None:
            base_url = os.environ.get(ENV_BASE_URL) or DEFAULT_BASE_URL
        if api_key is None:
            api_key = os.environ.get(ENV_API_KEY) or None
        if max_retries < 0:
            raise ValueError("max_retries must be >= 0")
        self.base_url = str(base_url).rstrip("/")
        self.api_key = api_key
        self.timeout = DEFAULT_TIMEOUT if timeout is NOT_GIVEN else to_timeout(timeout)
        self.max_retries = int(max_retries)
        self.default_headers = dict(default_headers or {})
        self.initial_retry_delay = float(initial_retry_delay)
        self.max_retry_delay = float(max_retry_delay)
        self.max_retry_after = float(max_retry_after)

    # ---- config
    def _config(self) -> dict[str, Any]:
        return dict(
            base_url=self.base_url,
            api_key=self.api_key,
            timeout=self.timeout,
            max_retries=self.max_retries,
            default_headers=self.default_headers,
            initial_retry_delay=self.initial_retry_delay,
            max_retry_delay=self.max_retry_delay,
            max_retry_after=self.max_retry_after,
        )

    @property
    def auth_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}

    def _headers(self) -> dict[str, str]:
        h = {
            "Accept": "application/json",
            "User-Agent": f"pickbrain-client/{__version__} httpx/{httpx.__version__}",
        }
        h.update(self.auth_headers)
        h.update(self.default_headers)
        return h

    def __repr__(self) -> str:
        key = "set" if self.api_key else "none"
        return f"{type(self).__name__}(base_url={self.base_url!r}, api_key={key}, max_retries={self.max_retries})"

    # ---- request building
    def _build_request(
        self,
        http: httpx.Client | httpx.AsyncClient,
        method: str,
        path: str,
        *,
        json: Any = None,
        params: Mapping[str, Any] | None = None,
        timeout: TimeoutLike = NOT_GIVEN,
        retries_taken: int = 0,
        accept: str | None = None,
    ) -> httpx.Request:
        headers = self._headers()
        if accept:
            headers["Accept"] = accept
        headers[RETRY_COUNT_HEADER] = str(retries_taken)
        clean_params = {k: v for k, v in (params or {}).items() if v is not None}
        return http.build_request(
            method,
            self.base_url + path,
            json=json,
            params=clean_params or None,
            headers=headers,
            timeout=self.timeout if timeout is NOT_GIVEN else to_timeout(timeout),
        )

    def _plan_timeout(self, budget_s: float, timeout: TimeoutLike) -> TimeoutLike:
        """plan() waits at least ``budget_s + PLAN_READ_MARGIN_S`` for the answer unless told otherwise."""
        if timeout is not NOT_GIVEN:
            return timeout
        read = self.timeout.read
        need = float(budget_s) + PLAN_READ_MARGIN_S
        if read is not None and read < need:
            return httpx.Timeout(
                connect=self.timeout.connect, read=need, write=self.timeout.write, pool=self.timeout.pool
            )
        return NOT_GIVEN

    # ---- retry policy
    def _remaining(self, max_retries: int | None) -> int:
        return self.max_retries if max_retries is None else max_retries

    def _retry_delay(self, retries_taken: int, headers: Mapping[str, str] | None) -> float:
        """How long to sleep before retry number ``retries_taken + 1``.

        A server's ``Retry-After`` wins (capped at ``max_retry_after``); else jittered exponential backoff.
        """
        if headers is not None:
            ra = parse_retry_after(headers)
            if ra is not None:
                return min(ra, self.max_retry_after)
        return backoff_delay(retries_taken, initial=self.initial_retry_delay, maximum=self.max_retry_delay)

    @staticmethod
    def _should_retry(response: httpx.Response) -> bool:
        return should_retry_status(response.status_code)

    @staticmethod
    def _connection_error(exc: Exception, request: httpx.Request) -> APIConnectionError:
        if isinstance(exc, httpx.TimeoutException):
            return APITimeoutError(f"Request timed out: {request.method} {request.url} ({exc!r})", request=request)
        return APIConnectionError(f"Connection error: {request.method} {request.url} ({exc!r})", request=request)

    @staticmethod
    def _log_retry(request: httpx.Request, delay: float, why: str, retries_taken: int, max_retries: int) -> None:
        log.info(
            "Retrying %s %s in %.3f seconds (%s; retry %d of %d)",
            request.method,
            request.url.path,
            delay,
            why,
            retries_taken + 1,
            max_retries,
        )

    # ---- bodies of the routes (shared by sync and async)
    @staticmethod
    def _step_body(
        joints: Any, scene: SceneLike | None, scene_id: str | None, planner: str, seed: int | None,
        last_status: str | None = None,
    ) -> dict[str, Any]:
        if (scene is None) == (scene_id is None):
            raise ValueError("step() needs exactly one of scene= or scene_id=")
        body: dict[str, Any] = {"joints": [float(j) for j in joints], "planner": planner}
        if scene is not None:
            body["scene"] = scene_payload(scene)
        else:
            body["scene_id"] = scene_id
        if seed is not None:
            body["seed"] = int(seed)
        if last_status is not None:
            # The previous answer's status: after a rejected move the service samples a different action.
            body["last_status"] = last_status
        return body

    @staticmethod
    def _render_body(scene: SceneLike, plan: PlanLike | None) -> dict[str, Any]:
        return {"scene": scene_payload(scene), "plan": None if plan is None else plan_payload(plan)}
