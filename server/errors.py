"""Error answers that cannot themselves fail: the 422 of a body holding NaN used to be a 500.

FastAPI's 422 echoes the offending input; Starlette serializes it with ``allow_nan=False``, so
``{"lr": NaN}`` (which Python's JSON parser accepts) made the error response raise. The handler
here makes every echoed value JSON-safe (non-finite numbers as text, long strings cut) before
answering.
"""

from __future__ import annotations

import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

MAX_ECHO = 200  # characters of an offending value echoed back


def json_safe(value: Any, depth: int = 0) -> Any:
    """``value`` with non-finite floats as strings, long strings and deep nesting cut."""
    if depth > 8:
        return "…"
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    if isinstance(value, (bool, int)) or value is None:
        return value
    if isinstance(value, str):
        return value if len(value) <= MAX_ECHO else value[:MAX_ECHO] + "…"
    if isinstance(value, bytes):
        return json_safe(value.decode("utf-8", "replace"), depth)
    if isinstance(value, dict):
        return {str(k)[:MAX_ECHO]: json_safe(v, depth + 1) for k, v in list(value.items())[:50]}
    if isinstance(value, (list, tuple, set)):
        return [json_safe(v, depth + 1) for v in list(value)[:50]]
    return json_safe(str(value), depth)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    errors = exc.errors() if isinstance(exc, RequestValidationError) else [{"msg": str(exc)}]
    return JSONResponse({"detail": json_safe(errors)}, status_code=422)


def install_error_handlers(app: FastAPI) -> None:
    """Answer request validation errors with a 422 that always serializes."""
    app.add_exception_handler(RequestValidationError, _validation_error)
