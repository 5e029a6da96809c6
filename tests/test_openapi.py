"""The OpenAPI document as a generated client reads it: every operation named by hand."""

from __future__ import annotations

import re

import pytest

from app.service import Settings, create_app


@pytest.fixture(scope="module")
def openapi(tmp_path_factory):
    database = tmp_path_factory.mktemp("openapi") / "service.db"
    return create_app(Settings(database_url=f"sqlite:///{database}")).openapi()


def test_every_operation_has_its_own_name(openapi):
    ids = []
    for path, operations in openapi["paths"].items():
        for method, operation in operations.items():
            # FastAPI's generated ids end with the path and the method: list_jobs_jobs_get
            generated_tail = re.sub(r"\W", "_", path) + f"_{method}"
            assert not operation["operationId"].endswith(generated_tail), (method, path, operation["operationId"])
            ids.append(operation["operationId"])
    assert all(re.fullmatch(r"[a-z]+(_[a-z]+)*", name) for name in ids), ids
    assert len(set(ids)) == len(ids)
    assert {"solve", "get_job", "list_jobs", "cancel_job", "analyze", "stream_job_events"} <= set(ids)
