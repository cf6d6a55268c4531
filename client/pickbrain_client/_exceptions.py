"""Exception hierarchy of the SDK (one class per HTTP status, openai-python style).

    PickbrainError
    ├── APIError                      (anything that came from talking to the service)
    │   ├── APIConnectionError        (no HTTP response: refused, reset, DNS, ...)
    │   │   └── APITimeoutError       (connect/read/write/pool timeout)
    │   ├── APIResponseValidationError(2xx whose body does not fit the expected model)
    │   └── APIStatusError            (a 4xx/5xx response)
    │       ├── BadRequestError            400
    │       ├── AuthenticationError        401
    │       ├── PermissionDeniedError      403
    │       ├── NotFoundError              404
    │       ├── ConflictError              409
    │       ├── UnprocessableEntityError   422
    │       ├── RateLimitError             429
    │       └── InternalServerError        >= 500
    │           └── ServiceUnavailableError 503
    └── JobTimeoutError               (wait_job gave up; also a TimeoutError)
"""
from __future__ import annotations

from typing import Any

import httpx

__all__ = [
    "PickbrainError",
    "APIError",
    "APIConnectionError",
    "APITimeoutError",
    "APIResponseValidationError",
    "APIStatusError",
    "BadRequestError",
    "AuthenticationError",
    "PermissionDeniedError",
    "NotFoundError",
    "ConflictError",
    "UnprocessableEntityError",
    "RateLimitError",
    "InternalServerError",
    "ServiceUnavailableError",
    "JobTimeoutError",
]


class PickbrainError(Exception):
    """Base of every exception the SDK raises on purpose."""


class APIError(PickbrainError):
    message: str
    request: httpx.Request | None
    body: object | None

    def __init__(self, message: str, *, request: httpx.Request | None = None, body: object | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.request = request
        self.body = body

    def __str__(self) -> str:
        return self.message


class APIConnectionError(APIError):
    """The service could not be reached (after all retries)."""

    def __init__(self, message: str = "Connection error.", *, request: httpx.Request | None = None) -> None:
        super().__init__(message, request=request, body=None)


class APITimeoutError(APIConnectionError):
    """The request timed out (after all retries)."""

    def __init__(self, message: str = "Request timed out.", *, request: httpx.Request | None = None) -> None:
        super().__init__(message, request=request)


class APIResponseValidationError(APIError):
    """A successful response whose body does not match the SDK's model of it."""

    response: httpx.Response
    status_code: int

    def __init__(self, message: str, *, response: httpx.Response, body: object | None) -> None:
        super().__init__(message, request=response.request, body=body)
        self.response = response
        self.status_code = response.status_code


class APIStatusError(APIError):
    """The service answered with a 4xx or 5xx status.

    Attributes: ``status_code``, ``body`` (parsed JSON or text), ``detail`` (the body's ``detail``
    field when FastAPI sent one), ``message`` (includes the detail), ``response``, ``request_id``.
    """

    status_code: int
    response: httpx.Response | None
    detail: Any
    request_id: str | None

    def __init__(
        self,
        message: str,
        *,
        body: object | None = None,
        response: httpx.Response | None = None,
        status_code: int | None = None,
    ) -> None:
        request = None
        if response is not None:
            try:
                request = response.request
            except RuntimeError:  # a Response built by hand has no request
                request = None
        super().__init__(message, request=request, body=body)
        self.response = response
        if status_code is None:
            status_code = response.status_code if response is not None else 0
        self.status_code = status_code
        self.detail = body.get("detail") if isinstance(body, dict) else None
        self.request_id = response.headers.get("x-request-id") if response is not None else None


class BadRequestError(APIStatusError):
    pass


class AuthenticationError(APIStatusError):
    pass


class PermissionDeniedError(APIStatusError):
    pass


class NotFoundError(APIStatusError):
    pass


class ConflictError(APIStatusError):
    pass


class UnprocessableEntityError(APIStatusError):
    pass


class RateLimitError(APIStatusError):
    pass


class InternalServerError(APIStatusError):
    """Any 5xx."""


class ServiceUnavailableError(InternalServerError):
    pass


class JobTimeoutError(PickbrainError, TimeoutError):
    """``wait_job`` reached its timeout before the job finished; ``job`` is the last state seen."""

    def __init__(self, message: str, *, job: Any = None) -> None:
        super().__init__(message)
        self.job = job


_STATUS_ERRORS: dict[int, type[APIStatusError]] = {
    400: BadRequestError,
    401: AuthenticationError,
    403: PermissionDeniedError,
    404: NotFoundError,
    409: ConflictError,
    422: UnprocessableEntityError,
    429: RateLimitError,
    503: ServiceUnavailableError,
}


def status_error_class(status_code: int) -> type[APIStatusError]:
    cls = _STATUS_ERRORS.get(status_code)
    if cls is not None:
        return cls
    if status_code >= 500:
        return InternalServerError
    return APIStatusError


def format_detail(detail: Any) -> str:
    """Human-readable form of a FastAPI ``detail``: a string, or a list of validation errors."""
    if isinstance(detail, str):
        return detail
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if isinstance(item, dict) and "msg" in item:
                loc = item.get("loc")
                where = ".".join(str(p) for p in loc) if isinstance(loc, (list, tuple)) else ""
                parts.append(f"{where}: {item['msg']}" if where else str(item["msg"]))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    return str(detail)
