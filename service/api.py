"""The HTTP API: a FastAPI app over the job store. It validates, queues and reads;
workers (other processes) solve.

Errors are RFC 9457 problem details (``application/problem+json``) everywhere,
validation errors with the field path and reason.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from schemas.jobs import ProblemDetails
from service.config import Settings, get_settings
from service.dispatch import make_dispatcher
from service.store import JobStore
from service.worker import open_database

log = logging.getLogger("lowdim.api")
PROBLEM_JSON = "application/problem+json"


class ProblemError(Exception):
    """An error the API answers with a problem details body."""

    def __init__(
        self,
        status: int,
        title: str,
        detail: str | None = None,
        headers: dict[str, str] | None = None,
        errors: list[dict[str, Any]] | None = None,
    ) -> None:
        super().__init__(detail or title)
        self.status, self.title, self.detail = status, title, detail
        self.headers, self.errors = headers or {}, errors


def problem_response(
    request: Request,
    status: int,
    title: str,
    detail: str | None = None,
    headers: dict[str, str] | None = None,
    errors: list[dict[str, Any]] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": "about:blank",
        "title": title,
        "status": status,
        "instance": request.url.path,
    }
    if detail is not None:
        body["detail"] = detail
    if errors is not None:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


_TITLES = {
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    409: "Conflict",
    413: "Content Too Large",
    415: "Unsupported Media Type",
    422: "Unprocessable Content",
    429: "Too Many Requests",
    500: "Internal Server Error",
}


def validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    """Pydantic's errors as ``{location, message, type}`` (JSON-safe)."""
    return [
        {
            "location": [str(part) for part in e.get("loc", ())],
            "message": str(e.get("msg", "")),
            "type": str(e.get("type", "")),
        }
        for e in exc.errors()
    ]


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request, exc.status, exc.title, exc.detail, exc.headers, exc.errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        title = _TITLES.get(exc.status_code, "Error")
        detail = exc.detail if isinstance(exc.detail, str) and exc.detail != title else None
        return problem_response(request, exc.status_code, title, detail, dict(exc.headers or {}))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = validation_errors(exc)
        first = errors[0] if errors else {"location": [], "message": "invalid request"}
        where = ".".join(first["location"])
        return problem_response(
            request, 422, _TITLES[422], f"{where}: {first['message']}", errors=errors
        )

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s", request.url.path)
        return problem_response(request, 500, _TITLES[500], "the server failed; see its log")


class BodySizeLimit:
    """Refuse request bodies over ``limit`` bytes with 413, by Content-Length or by
    counting what arrives (a chunked body has no length)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers", ()))
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await self._refuse(scope, send)
            return
        seen = 0

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLargeError
            return message

        try:
            await self.app(scope, counted, send)
        except _TooLargeError:
            await self._refuse(scope, send)

    async def _refuse(self, scope: Scope, send: Send) -> None:
        request = Request(scope)
        response = problem_response(
            request, 413, _TITLES[413], f"request bodies are limited to {self.limit} bytes"
        )
        await response(scope, _empty_receive, send)


class _TooLargeError(Exception):
    pass


async def _empty_receive() -> Message:
    return {"type": "http.disconnect"}


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API over the job table of ``settings`` (default: the environment's)."""
    settings = settings or get_settings()
    store = JobStore(settings.job_database_url)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        store.create_tables()
        yield
        store.close()

    app = FastAPI(
        title="lowdim",
        version="1",
        summary="Physically valid human motion from a sparse sketch.",
        description=(
            "Submit a job spec (a sketch of a motion: phases, contacts, poses, a basis of "
            "motion-capture clips), poll the job, download the synthesized motion as BVH. "
            "Every request but the health checks needs `Authorization: Bearer <api key>`."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.store = store
    app.state.db = None
    app.state.dispatch = make_dispatcher(settings)
    _install_error_handlers(app)
    app.add_middleware(BodySizeLimit, limit=settings.max_body_bytes)

    from service.routes_jobs import router as jobs_router
    from service.routes_library import router as library_router
    from service.routes_ops import router as ops_router

    app.include_router(jobs_router)
    app.include_router(library_router)
    app.include_router(ops_router)
    _document_problems(app)
    _serve_studio(app, settings)
    return app


def _serve_studio(app: FastAPI, settings: Settings) -> None:
    """The studio's static bundle at ``/`` (after the API routes, which win)."""
    folder = settings.studio_dir
    if (folder / "index.html").is_file():
        app.mount("/", StaticFiles(directory=folder, html=True), name="studio")
        return

    @app.get("/", include_in_schema=False)
    def _no_studio() -> None:
        raise ProblemError(
            404, "Not Found", "the studio is not built: run `make studio` (npm) and restart"
        )


def _document_problems(app: FastAPI) -> None:
    """Declare every error response as what it is: problem+json with the RFC 9457
    fields (FastAPI documents its own 422 as plain JSON of another shape)."""
    from fastapi.openapi.utils import get_openapi

    def schema() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        document = get_openapi(
            title=app.title,
            version=app.version,
            summary=app.summary,
            description=app.description,
            routes=app.routes,
        )
        components = document.setdefault("components", {}).setdefault("schemas", {})
        components["ProblemDetails"] = ProblemDetails.model_json_schema(
            ref_template="#/components/schemas/{model}"
        )
        components.pop("HTTPValidationError", None)
        components.pop("ValidationError", None)
        problem = {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/ProblemDetails"}}}
        for path, operations in document.get("paths", {}).items():
            for method, operation in operations.items():
                responses = operation.setdefault("responses", {})
                if path.startswith("/v1/"):
                    responses.setdefault("401", {"description": "missing or unknown API key"})
                if method == "post":
                    responses.setdefault("413", {"description": "request body too large"})
                if operation.get("parameters") or operation.get("requestBody"):
                    responses.setdefault("422", {"description": "invalid request"})
                for code, response in responses.items():
                    if code.isdigit() and int(code) >= 400:
                        response["content"] = problem
                        response.setdefault("description", _TITLES.get(int(code), "error"))
        app.openapi_schema = document
        return document

    app.openapi = schema  # type: ignore[method-assign]


def database(request: Request) -> Any:
    """The motion database, opened on first use (indexing a large one takes a while)."""
    app = request.app
    if app.state.db is None:
        app.state.db = open_database(app.state.settings)
    return app.state.db
