"""GET /metrics: the Prometheus text exposition (behind the API key when one is set)."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Response

from app.service.deps import ServicesDep
from app.service.metrics import CONTENT_TYPE

router = APIRouter(tags=["health"])


@router.get(
    "/metrics",
    operation_id="metrics",
    response_class=Response,
    summary="Prometheus metrics",
    responses={200: {"content": {CONTENT_TYPE: {}}, "description": "the Prometheus text format"}},
)
async def metrics(services: ServicesDep) -> Response:
    """Jobs by status, queue depth, solve, iteration and analysis durations, planner calls, tokens, latencies,
    errors and fallbacks by planner and model, webhook deliveries by outcome, HTTP requests. What solves
    record is read from the database (right across processes and machines); HTTP and analysis numbers are
    this server process's."""
    return Response(await asyncio.to_thread(services.metrics.render), media_type=CONTENT_TYPE)
