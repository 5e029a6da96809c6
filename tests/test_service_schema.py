"""Property-based checks of the whole API from its OpenAPI schema (schemathesis, bounded examples):
no 5xx, and every response matches the documented status codes, content types and schemas."""

from __future__ import annotations

import pytest
import schemathesis
from conftest import LiveServer
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory):
    # Generated plans can be slow to analyse (a large CP rank): the time limit turns them into quick 422s.
    server = LiveServer(
        tmp_path_factory.mktemp("schema") / "service.db", env={"TENSORCOORD_ANALYSIS_TIMEOUT": "5"}
    ).start()
    try:
        yield schemathesis.openapi.from_url(f"{server.base_url}/openapi.json")
    finally:
        server.stop()


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_the_api_keeps_its_contract(case):
    case.call_and_validate(checks=CHECKS, timeout=30)
