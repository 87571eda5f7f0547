"""/docs (Swagger UI) and /redoc with their JavaScript and CSS served by the service itself.

FastAPI's own pages load Swagger UI, ReDoc and a favicon from CDNs, so they stay blank where the
service has no internet access. These pages are the same (FastAPI's ``get_swagger_ui_html`` and
``get_redoc_html``) with every asset under ``ASSETS_URL``, served from the copies that the
``fastapi-offline`` package ships (Swagger UI 5.x ``swagger-ui-bundle.js``/``swagger-ui.css``,
ReDoc's ``redoc.standalone.js``, ``favicon.png``). Swagger UI's online validator badge is off
(``validatorUrl: null``) and ReDoc loads no Google Fonts: the pages reach nothing outside the
service. Like FastAPI's, the pages and assets take no API key (only the /v1 routes do).
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

ASSETS_URL = "/docs/assets"
ASSETS_PACKAGE = ("fastapi_offline", "static")  # (package, folder in it) with the files below
SWAGGER_JS, SWAGGER_CSS, REDOC_JS, FAVICON = (
    "swagger-ui-bundle.js",
    "swagger-ui.css",
    "redoc.standalone.js",
    "favicon.png",
)


def add_offline_docs(app: FastAPI, docs_url: str | None = "/docs", redoc_url: str | None = "/redoc") -> None:
    """Adds the docs pages and their assets to ``app``, which was made with docs_url=redoc_url=None."""
    app.mount(ASSETS_URL, StaticFiles(packages=[ASSETS_PACKAGE]), name="docs-assets")

    def asset(request: Request, name: str) -> str:
        return f"{_root(request)}{ASSETS_URL}/{name}"

    def openapi(request: Request) -> str:
        if app.openapi_url is None:  # the pages render the schema: an app without one is misconfigured
            raise RuntimeError("the docs pages need the app's openapi_url")
        return _root(request) + app.openapi_url

    if docs_url is not None:
        oauth2_url = app.swagger_ui_oauth2_redirect_url

        @app.get(docs_url, include_in_schema=False)
        async def swagger_ui(request: Request) -> HTMLResponse:
            return get_swagger_ui_html(
                openapi_url=openapi(request),
                title=f"{app.title} - Swagger UI",
                oauth2_redirect_url=_root(request) + oauth2_url if oauth2_url else None,
                init_oauth=app.swagger_ui_init_oauth,
                swagger_js_url=asset(request, SWAGGER_JS),
                swagger_css_url=asset(request, SWAGGER_CSS),
                swagger_favicon_url=asset(request, FAVICON),
                swagger_ui_parameters={"validatorUrl": None, **(app.swagger_ui_parameters or {})},
            )

        if oauth2_url:

            @app.get(oauth2_url, include_in_schema=False)
            async def swagger_ui_redirect() -> HTMLResponse:
                return get_swagger_ui_oauth2_redirect_html()

    if redoc_url is not None:

        @app.get(redoc_url, include_in_schema=False)
        async def redoc(request: Request) -> HTMLResponse:
            return get_redoc_html(
                openapi_url=openapi(request),
                title=f"{app.title} - ReDoc",
                redoc_js_url=asset(request, REDOC_JS),
                redoc_favicon_url=asset(request, FAVICON),
                with_google_fonts=False,
            )


def _root(request: Request) -> str:
    """The ASGI root_path (a proxy's prefix), as FastAPI's own docs pages use it."""
    return request.scope.get("root_path", "").rstrip("/")
