"""The HTTP wire contract: pydantic models of every request and answer body (``models``), used by
the service to validate and document (OpenAPI) and by the Python client to build and read them.
docs/API.md describes the same fields; tests/test_api_contract.py checks the two agree."""
