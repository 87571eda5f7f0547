"""The FastAPI application: ``create_app(settings)``; the model is loaded in the lifespan.

Loading runs in a background thread (``load_in_background``) so /livez answers at once and
/readyz turns 200 only after the manifest, graph hashes and feature caches are verified and both
graphs ran once.
"""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Route

from dclpose.api.models import FrameSpec, JsonPoseRequest, Problem, SymmetrySpec
from dclpose.service.deps import require_api_key
from dclpose.service.docs_ui import add_offline_docs
from dclpose.service.loader import load_engine
from dclpose.service.metrics import Metrics
from dclpose.service.middleware import ServiceMiddleware
from dclpose.service.problems import MEDIA_TYPE, PoseError, field_path, problem_body
from dclpose.service.routes import health, metrics, objects, pose
from dclpose.service.settings import Settings, get_settings

log = logging.getLogger("service")

HTTP_KINDS = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    408: "request_timeout",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
}


def _problem_response(
    request: Request,
    kind: str,
    detail: str,
    field: str | None = None,
    headers: dict | None = None,
    status: int | None = None,
) -> JSONResponse:
    request.app.state.metrics.errors.inc(type=kind)
    rid = getattr(request.state, "request_id", None)
    body = problem_body(kind, detail, request.url.path, rid, field, status)
    return JSONResponse(body, status_code=body["status"], headers=headers, media_type=MEDIA_TYPE)


async def _on_problem(request: Request, exc: PoseError) -> JSONResponse:
    if exc.kind == "internal_error":
        log.error("internal error: %s", exc.detail)
    return _problem_response(request, exc.kind, exc.detail, exc.field, exc.headers)


async def _on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    first = errors[0] if errors else {}
    field = field_path(*first.get("loc", ()))
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return _problem_response(request, "validation_error", f"{field}: {first.get('msg', 'invalid')}{more}", field)


ROUTERS = (pose.router, objects.router, health.router, metrics.router)


def _all_routes(app: FastAPI) -> list:
    """Returns the app's routes with methods: its own and those of the routers it includes."""
    routes = [r for r in app.router.routes if getattr(r, "methods", None)]
    return routes + [r for router in ROUTERS for r in router.routes if getattr(r, "methods", None)]


def _allowed_methods(request: Request) -> list[str]:
    """Returns the methods of every route whose path matches the request's (Starlette lists only
    the first matching route's in a 405, e.g. GET alone for /v1/objects, which also takes POST)."""
    methods: set[str] = set()
    for route in _all_routes(request.app):
        if route.matches(request.scope)[0] != Match.NONE:
            methods |= set(route.methods)
    return sorted(methods | {"OPTIONS"}) if methods else []


async def _on_http(request: Request, exc: StarletteHTTPException) -> Response:
    headers = dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 405:
        allowed = _allowed_methods(request)
        if allowed:
            headers["Allow"] = ", ".join(allowed)
            if request.method == "OPTIONS":  # what a resource allows: 204 with Allow, no body
                return Response(status_code=204, headers=headers)
    kind = HTTP_KINDS.get(exc.status_code, "bad_request" if exc.status_code < 500 else "internal_error")
    return _problem_response(request, kind, str(exc.detail), headers=headers or None, status=exc.status_code)


def _load(app: FastAPI) -> None:
    try:
        app.state.engine = load_engine(app.state.settings, app.state.metrics)
        app.state.metrics.ready.set(1)
    except Exception as e:  # noqa: BLE001 - reported by /readyz and the log, the process stays up
        log.exception("loading the model failed")
        app.state.load_error = f"{type(e).__name__}: {e}"


@asynccontextmanager
async def lifespan(app: FastAPI):
    settings: Settings = app.state.settings
    app.state.metrics.ready.set(0)
    task = None
    if settings.model_dir is None:
        app.state.load_error = "no model folder: set POSE_MODEL_DIR or pass --model-dir"
        log.warning("%s; /readyz stays 503", app.state.load_error)
    elif settings.load_in_background:
        task = asyncio.get_running_loop().run_in_executor(None, _load, app)
    else:
        await asyncio.to_thread(_load, app)
    try:
        yield
    finally:
        if task is not None and not task.done():
            log.info("shutting down while the model is still loading; waiting for it")
            await task
        engine = app.state.engine
        if engine is not None:
            engine.close()
        app.state.engine = None


SECURITY_SCHEMES = {
    "bearerAuth": {
        "type": "http",
        "scheme": "bearer",
        "description": "one of POSE_API_KEYS as `Authorization: Bearer <key>`",
    },
    "apiKeyHeader": {
        "type": "apiKey",
        "in": "header",
        "name": "X-API-Key",
        "description": "one of POSE_API_KEYS as `X-API-Key: <key>`",
    },
}
# either scheme; {} = none, for instances without POSE_API_KEYS (the default: open)
API_KEY_SECURITY: list[dict[str, list[str]]] = [{"bearerAuth": []}, {"apiKeyHeader": []}, {}]


def _openapi(app: FastAPI):
    def build() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in (FrameSpec, JsonPoseRequest, SymmetrySpec, Problem):
            s = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, d in s.pop("$defs", {}).items():
                comps.setdefault(name, d)
            comps[model.__name__] = s
        for path in schema.get("paths", {}).values():  # FastAPI's default 422 body is not what we send
            for op in path.values():
                resp = op.get("responses", {}).get("422", {})
                resp.get("content", {}).pop("application/json", None)
        comps.pop("HTTPValidationError", None)
        comps.pop("ValidationError", None)
        schema["components"]["securitySchemes"] = SECURITY_SCHEMES
        for router in ROUTERS:  # the /v1 routes take the API key (when POSE_API_KEYS is set)
            if not any(d.dependency is require_api_key for d in router.dependencies):
                continue
            for route in router.routes:
                if not isinstance(route, Route):  # (APIRoute is one) mounts and websockets have no methods
                    continue
                for method in (route.methods or set()) - {"HEAD"}:
                    op = schema["paths"].get(route.path_format, {}).get(method.lower())
                    if op is not None:
                        op["security"] = API_KEY_SECURITY
        app.openapi_schema = schema
        return schema

    return build


def create_app(settings: Settings | None = None) -> FastAPI:
    """Returns the service app; the model loads when the app's lifespan starts."""
    settings = settings or get_settings()
    app = FastAPI(
        title="DCL-Net 6D pose service",
        version="1.0.0",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,  # add_offline_docs: /docs and /redoc without a CDN
        description="6D object pose from RGB-D with DCL-Net on onnxruntime. Poses map object -> camera "
        "(X_cam = R X_obj + t); every unit is named in the request and echoed in the answer. "
        "Errors are RFC 9457 application/problem+json with a stable `code`.",
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    app.state.engine = None
    app.state.load_error = None
    # FastAPI.exception_handler(cls)(handler) is add_exception_handler: Starlette types its handler
    # as taking any Exception, so a handler of one exception class only type-checks this way.
    app.exception_handler(PoseError)(_on_problem)
    app.exception_handler(RequestValidationError)(_on_validation)
    app.exception_handler(StarletteHTTPException)(_on_http)
    app.add_middleware(
        ServiceMiddleware,
        metrics=app.state.metrics,
        max_body_bytes=settings.max_upload_bytes,
        request_timeout_s=settings.request_timeout_s,
    )
    for router in ROUTERS:  # pose and objects (/v1/...) are behind the API key
        app.include_router(router)
    add_offline_docs(app)  # like FastAPI's /docs and /redoc (no API key), assets served here
    app.openapi = _openapi(app)  # type: ignore[method-assign]  # FastAPI's documented override of the schema
    return app


def create_worker_app() -> FastAPI:
    """The app of one worker process of ``dclpose serve --workers N`` (uvicorn imports it by name in
    each process): the settings from the environment, which the parent exported, and the logging
    they ask for (a fresh process has none)."""
    from dclpose.service.logs import configure_logging

    settings = get_settings()
    configure_logging(settings.log_format, settings.log_level)
    return create_app(settings)
