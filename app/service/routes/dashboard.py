"""The dashboard: its pages and static files (public), and the figures API (behind the API key when one is set).

Plotly.js comes in two bundles built for the dashboard (``static/vendor/build/``), vendored in ``static/vendor/`` and
served from this service, so the dashboard works offline: the 2D one (every panel but one) and the 3D one
(loaded by the pages only for a 3D figure). They are compressed once and cached by browsers for a day; the
pages' own files are revalidated on every load.
"""

from __future__ import annotations

import asyncio
import functools
import gzip
from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, Query
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from app.api_models import AnalyzeRequest
from app.core.models import SolveConfig
from app.service import compute, figures
from app.service.deps import JobDep, ServicesDep
from app.service.errors import ApiError, ErrorResponse, not_found
from app.service.models import Job
from app.service.resources import resource_dir
from app.service.schemas import ANALYZE_EXAMPLES

STATIC_DIR = resource_dir("static")
VENDOR_SCRIPTS = ("plotly-2d", "plotly-3d")  # static/vendor/<name>.min.js
_CACHE_VENDOR = {"Cache-Control": "public, max-age=86400"}
_NO_CACHE = {"Cache-Control": "no-cache"}

router = APIRouter(tags=["dashboard"])


# ---------------------------------------------------------------- pages and static files


def _page(name: str) -> FileResponse:
    return FileResponse(STATIC_DIR / name, media_type="text/html", headers=_NO_CACHE)


@router.get("/", include_in_schema=False)
async def jobs_page() -> FileResponse:
    return _page("index.html")


@router.get("/dashboard/jobs/{job_id}", include_in_schema=False)
async def run_page(job_id: str) -> FileResponse:
    return _page("run.html")


@router.get("/dashboard/experiments/{experiment_id}", include_in_schema=False)
async def experiment_page(experiment_id: str) -> FileResponse:
    return _page("experiment.html")


@router.get("/dashboard/analyze", include_in_schema=False)
async def analyze_page() -> FileResponse:
    return _page("analyze.html")


@router.get("/static/vendor/{name}.min.js", include_in_schema=False)
async def vendor_script(name: str, accept_encoding: Annotated[str, Header()] = "") -> Response:
    """A vendored Plotly.js bundle, gzip-compressed when the client takes it (compressed once, then kept)."""
    if name not in VENDOR_SCRIPTS:
        raise not_found(
            ["path", "name"],
            f"no script '{name}.min.js'; the vendored scripts are {', '.join(n + '.min.js' for n in VENDOR_SCRIPTS)}",
        )
    plain, compressed = await asyncio.to_thread(_vendor_script, name)
    headers = {**_CACHE_VENDOR, "Vary": "Accept-Encoding"}
    if "gzip" in accept_encoding.lower():
        return Response(compressed, media_type="text/javascript", headers={**headers, "Content-Encoding": "gzip"})
    return Response(plain, media_type="text/javascript", headers=headers)


@functools.cache
def _vendor_script(name: str) -> tuple[bytes, bytes]:
    plain = (STATIC_DIR / "vendor" / f"{name}.min.js").read_bytes()
    return plain, gzip.compress(plain, compresslevel=9, mtime=0)


class StaticDirectory(StaticFiles):
    """The dashboard's own files (mounted at /static after the routes above): revalidated on every load."""

    def file_response(self, *args, **kwargs) -> Response:
        response = super().file_response(*args, **kwargs)
        response.headers.update(_NO_CACHE)
        return response


# ---------------------------------------------------------------- figures of a job

NOT_FOUND = {404: {"model": ErrorResponse, "description": "no such job, figure or iteration (named in loc)"}}


class FigureIndex(BaseModel):
    names: list[str]
    agent_colors: dict[str, str]
    iterations: list[int]
    final: bool = Field(description="whether iteration=final (the final plans, after repair) is available")


@router.get(
    "/jobs/{job_id}/figures",
    operation_id="list_job_figures",
    response_model=FigureIndex,
    responses=NOT_FOUND,
    tags=["figures"],
    summary="The figure names of a job, its iterations and its agents' colours",
)
async def job_figure_index(services: ServicesDep, job: JobDep) -> FigureIndex:
    summaries = await services.db(services.repository.list_iterations, job.id)
    ids = [a["id"] for a in job.instance["agents"]]
    return FigureIndex(
        names=list(figures.FIGURE_NAMES),
        agent_colors=figures.agent_colors(ids),
        iterations=[summary.index for summary in summaries],
        final=job.final_plans is not None,
    )


@router.get(
    "/jobs/{job_id}/figures/{name}",
    operation_id="get_job_figure",
    responses=NOT_FOUND,
    tags=["figures"],
    summary="One Plotly figure (data, layout, frames) of one iteration of a job",
)
async def job_figure(
    services: ServicesDep,
    job: JobDep,
    name: Annotated[str, PathParam(description="one of the names GET /jobs/{job_id}/figures lists")],
    iteration: Annotated[
        str | None,
        Query(
            description="iteration number from 1, or 'final'; default the last", max_length=12, examples=["1", "final"]
        ),
    ] = None,
    agent: Annotated[
        str | None,
        Query(
            description="the id of an agent to highlight (its path emphasised, the "
            "others dimmed) in the figures that show agents",
            max_length=64,
            examples=["r0"],
        ),
    ] = None,
) -> Response:
    """Plotly figure JSON built from what was stored (no analysis is recomputed); draw it with
    `Plotly.newPlot(div, figure)`. The grid figure carries animation frames named "0".."T" (one per timestep).
    The conflict heat map counts the exact conflicts of every stored iteration per cell. Built in a worker
    process."""
    if name not in figures.FIGURES:
        raise not_found(["path", "name"], f"no figure '{name}'; the figures are: {', '.join(figures.FIGURE_NAMES)}")
    ids = [a["id"] for a in job.instance["agents"]]
    if agent is not None and agent not in ids:
        raise ApiError(
            422,
            ["query", "agent"],
            f"no agent '{agent}' in job {job.id}; its agents are {', '.join(ids[:8])}{', ...' if len(ids) > 8 else ''}",
            "value_error",
        )
    repo = services.repository
    final = iteration == "final"
    selected = job.iterations_done + 1 if final else await _iteration_number(services, job, iteration)
    analysis = None
    if name not in figures.WITHOUT_ANALYSIS:
        analysis = await (
            _final_analysis(services, job) if final else services.db(repo.iteration_analysis, job.id, selected)
        )
    summaries = await services.db(repo.list_iterations, job.id) if name == "convergence" else []
    history = await services.db(repo.iteration_conflicts, job.id) if name in figures.NEEDS_HISTORY else []
    try:
        document = await services.figures.run(
            compute.figure_to_json,
            name,
            analysis,
            job.instance,
            [s.model_dump(mode="json") for s in summaries],
            job.repair if final else None,
            selected,
            agent if name in figures.AGENT_FIGURES else None,
            history,
        )
    except figures.FigureError as exc:
        raise ApiError(422, ["path", "name"], str(exc), "figure_unavailable") from exc
    return Response(document, media_type="application/json")


async def _iteration_number(services, job: Job, iteration: str | None) -> int:
    last = await services.db(services.repository.last_iteration_number, job.id)
    if last is None:
        raise not_found(["query", "iteration"], f"job {job.id} has no iterations yet")
    if iteration is None:
        return last
    if not iteration.isdigit():
        raise ApiError(
            422,
            ["query", "iteration"],
            f"'{iteration}' is not an iteration number (1, 2, ...) or 'final'",
            "value_error",
        )
    if not 1 <= int(iteration) <= last:
        raise not_found(
            ["query", "iteration"], f"iteration {iteration} is out of range: job {job.id} has iterations 1 to {last}"
        )
    return int(iteration)


async def _final_analysis(services, job: Job) -> bytes:
    """The stored analysis of the final plans; a job finished before it was stored gets it computed once."""
    if job.final_plans is None:
        raise not_found(["query", "iteration"], f"job {job.id} has no final plans yet")
    analysis = await services.db(services.repository.final_analysis, job.id)
    if analysis is None:
        params = SolveConfig.model_validate(job.config).analysis_params().model_dump()
        document = await services.analysis.analyze_json(job.final_plans, job.instance, params, limits=None)
        analysis = await services.db(services.repository.store_final_analysis, job.id, document)
    return analysis


# ---------------------------------------------------------------- figures of a pasted plan


class AnalyzeFiguresResponse(BaseModel):
    analysis: dict[str, Any] = Field(description="the Analysis JSON, as POST /analyze returns it")
    conflicts: list[dict[str, Any]] | None = Field(description="exact conflicts; null without the instance")
    agent_colors: dict[str, str]
    figures: dict[str, dict[str, Any]] = Field(description="Plotly figure JSON by name, or {'error': why}")


@router.post(
    "/figures/analyze",
    operation_id="get_analysis_figures",
    response_model=AnalyzeFiguresResponse,
    tags=["figures"],
    summary="Analyse a joint plan and return its scores with every figure",
)
async def analyze_figures(
    services: ServicesDep, body: Annotated[AnalyzeRequest, Body(openapi_examples=ANALYZE_EXAMPLES)]
) -> Response:
    """The body of POST /analyze; the answer adds the figures the analyze page draws."""
    document = await services.analysis.run(
        compute.analysis_figures_to_json, body.plans, body.instance, body.params.model_dump(), services.settings.limits
    )
    return Response(document, media_type="application/json")
