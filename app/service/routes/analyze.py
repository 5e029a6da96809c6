"""POST /analyze: the analysis of a joint plan someone already has, CC first, as the CLI's ``--json``."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Query
from fastapi.responses import Response

from app.api_models import AnalyzeRequest, Detail
from app.core.tensor.analysis import Analysis
from app.service.deps import ServicesDep
from app.service.schemas import ANALYZE_EXAMPLES

router = APIRouter(tags=["analyze"])


@router.post(
    "/analyze",
    operation_id="analyze",
    response_model=Analysis,
    summary="Analyse a joint plan: CC, CP rank, conflicts, Tucker",
)
async def analyze_plan(
    services: ServicesDep,
    body: Annotated[AnalyzeRequest, Body(openapi_examples=ANALYZE_EXAMPLES)],
    detail: Annotated[
        Detail, Query(description="`full` adds the CP factors (`cp`: agents x R*, R* >= N, so N^2 numbers and more)")
    ] = "default",
) -> Response:
    """CC = (R* - N) / N and R*, the rank curve, residual rho and conflict scores, the residual detections,
    Tucker factors; with the instance also the exact conflicts (the ground truth), task success, costs and
    the residual detector's precision and recall against the exact conflicts.

    The computation runs in a worker process; the answer is the core `Analysis` JSON, with `cp` null unless
    `detail=full`. Where the rank search passes `params.rank_time_limit`, `cp_rank` is the best upper bound
    found, `cp_rank_exact` false and `cp_rank_message` says so."""
    document = await services.analysis.analyze_json(
        body.plans, body.instance, body.params.model_dump(), detail, services.settings.limits
    )
    return Response(document, media_type="application/json")
