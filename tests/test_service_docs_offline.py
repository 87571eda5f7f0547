"""/docs (Swagger UI) and /redoc work without internet access: every asset comes from the service.

The pages must name no http(s):// URL (no CDN, no Google Fonts, no validator badge), and every
asset they load must be answered here, with its content type, without an API key (as FastAPI's
own /docs is). The last test renders /docs in headless Chromium, with every host but 127.0.0.1
unresolvable, and checks the operations in the DOM; it is skipped where no chromium is on PATH
(Debian: apt-get install chromium).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest
from clients_support import ThreadServer
from fastapi.testclient import TestClient

from dclpose.service.main import create_app
from dclpose.service.settings import Settings

KEY = "docs-test-key"
EXPECTED_TYPE = {".js": "javascript", ".css": "text/css", ".png": "image/png", ".json": "application/json"}


@pytest.fixture(scope="module")
def client():
    # API keys on: the docs, their assets and /openapi.json must still answer without one. No model.
    with TestClient(create_app(Settings(api_keys=[KEY]))) as c:
        yield c


def referenced_urls(html: str) -> list[str]:
    """src/href attributes, Swagger UI's spec url and ReDoc's spec-url in a docs page."""
    urls = re.findall(r'\b(?:src|href|spec-url)="([^"]+)"', html)
    urls += re.findall(r"\burl: '([^']+)'", html)
    return urls


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_page_names_no_outside_url(client, page):
    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert not re.findall(r"https?://", r.text), "the docs page loads something from outside the service"
    assert "fonts.googleapis" not in r.text
    urls = referenced_urls(r.text)
    assert urls and all(u.startswith("/") and not u.startswith("//") for u in urls), urls


@pytest.mark.parametrize(
    "page, wanted",
    [
        ("/docs", {"swagger-ui-bundle.js", "swagger-ui.css", "favicon.png", "openapi.json"}),
        ("/redoc", {"redoc.standalone.js", "favicon.png", "openapi.json"}),
    ],
)
def test_every_asset_of_the_docs_is_served_here_without_a_key(client, page, wanted):
    urls = referenced_urls(client.get(page).text)
    assert {u.rsplit("/", 1)[-1] for u in urls} >= wanted, urls
    for url in urls:
        r = client.get(url)  # no API key
        assert r.status_code == 200, (url, r.status_code)
        suffix = "." + url.rsplit(".", 1)[-1]
        assert EXPECTED_TYPE[suffix] in r.headers["content-type"], (url, r.headers["content-type"])
        assert len(r.content) > 1000 if suffix != ".png" else r.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert client.get("/v1/objects").status_code == 401  # while the /v1 routes do take the key


def test_the_bundled_swagger_ui_reads_openapi_3_1(client):
    """FastAPI writes OpenAPI 3.1, which Swagger UI renders from version 5 on (4.x shows an error)."""
    assert client.get("/openapi.json").json()["openapi"].startswith("3.1")
    js = client.get("/docs/assets/swagger-ui-bundle.js").text
    assert re.search(r'PACKAGE_VERSION:"5\.\d+\.\d+"', js)
    assert '"validatorUrl": null' in client.get("/docs").text  # no badge image from validator.swagger.io


def test_docs_oauth2_redirect_page_is_kept(client):
    r = client.get("/docs/oauth2-redirect")
    assert r.status_code == 200 and "oauth2" in r.text.lower()


CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (Debian: apt-get install chromium)")
def test_headless_chromium_renders_the_operations_offline(tmp_path):
    app = create_app(Settings(api_keys=[KEY]))  # no model: /docs needs none
    with ThreadServer(app) as srv:
        cmd = [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--disable-extensions",
            "--disable-background-networking",
            f"--user-data-dir={tmp_path / 'profile'}",
            # any host but the service's is unresolvable: a CDN asset could not load even with internet
            "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
            "--window-size=1280,900",
            "--virtual-time-budget=8000",
            "--dump-dom",
            f"{srv.url}/docs",
        ]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    dom = done.stdout
    assert done.returncode == 0, done.stderr[-2000:]
    assert 'class="swagger-ui' in dom, dom[:2000]
    assert "Failed to load API definition" not in dom and "Unable to render this definition" not in dom
    blocks = re.findall(r'<div class="opblock opblock-(\w+)[^"]*" id="operations-[^"]*"', dom)
    assert len(blocks) >= 6, blocks  # every route of the schema, e.g. pose, objects x3, livez, readyz, metrics
    assert re.search(r'<div class="opblock opblock-post[^"]*" id="operations-pose-[^"]*"', dom)
    assert 'data-path="/v1/pose"' in dom
    assert "DCL-Net 6D pose service" in dom
