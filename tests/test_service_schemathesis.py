"""Property-based API test: schemathesis generates requests from the service's own OpenAPI
schema (every operation, valid and invalid bodies) and no answer may be a 5xx.

The app is the real one (routes, validation, decoding, preprocessing, batcher, problem+json);
only the onnxruntime graphs are replaced by the FakeNetwork of test_service_support, so the run
stays fast and exercises the code that decides between 2xx and 4xx. Bounded: a fixed number of
examples per operation, no shrinking deadline. To run a longer campaign:

    SCHEMATHESIS_EXAMPLES=500 .venv/bin/python -m pytest -q tests/test_service_schemathesis.py
"""

import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

schemathesis = pytest.importorskip("schemathesis")
from schemathesis.checks import not_a_server_error  # noqa: E402
from test_service_support import fake_engine  # noqa: E402

from dclpose.service.deps import get_engine  # noqa: E402
from dclpose.service.main import create_app  # noqa: E402
from dclpose.service.settings import Settings  # noqa: E402

EXAMPLES = int(os.environ.get("SCHEMATHESIS_EXAMPLES", "25"))


def _app(tmp_dir):
    app = create_app(Settings(max_upload_bytes=2_000_000, onboard_dir=tmp_dir / "onboarded"))
    engine = fake_engine(tmp_dir, metrics=app.state.metrics)
    app.dependency_overrides[get_engine] = lambda: engine
    return app


_TMP = Path(tempfile.mkdtemp(prefix="schemathesis-"))
schema = schemathesis.openapi.from_asgi("/openapi.json", _app(_TMP))


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_no_input_gives_a_server_error(case):
    case.call_and_validate(checks=[not_a_server_error])
