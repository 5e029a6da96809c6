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


def _resolved(openapi, schema):
    """``schema`` itself, or the component it refers to."""
    ref = schema.get("$ref")
    return openapi["components"]["schemas"][ref.rsplit("/", 1)[1]] if ref else schema


def _not_null(openapi, schema):
    return _resolved(openapi, next(s for s in schema.get("anyOf", [schema]) if s.get("type") != "null"))


def test_the_instance_the_conflicts_and_the_repair_report_are_typed(openapi):
    schemas = openapi["components"]["schemas"]
    for model in ("SolveRequest", "AnalyzeRequest", "JobPublic"):
        instance = _not_null(openapi, schemas[model]["properties"]["instance"])
        assert set(instance["required"]) == {"grid", "horizon", "agents"}, model
        agent = _resolved(openapi, instance["properties"]["agents"]["items"])
        assert {"id", "start", "goal", "pickups", "pickup"} <= set(agent["properties"])
    job = schemas["JobPublic"]["properties"]
    conflict = _resolved(openapi, _not_null(openapi, job["final_conflicts"])["items"])
    assert conflict["properties"]["kind"]["enum"] == ["vertex", "swap"]
    repair = _not_null(openapi, job["repair"])
    assert {"method", "solved", "changed_agents", "sum_of_costs_before", "sum_of_costs_after"} <= set(
        repair["properties"]
    )


def test_the_instance_is_still_validated_by_the_core_and_its_messages():
    from pydantic import ValidationError

    from app.api_models import SolveRequest

    # the schema's shape is documentation: the core's parser names the field of any problem (docs/domain.md)
    assert SolveRequest.model_validate({"instance": {"agents": "none"}}).instance == {"agents": "none"}
    with pytest.raises(ValidationError) as not_an_object:
        SolveRequest.model_validate({"instance": [1, 2]})
    assert not_an_object.value.errors()[0]["type"] == "dict_type"
