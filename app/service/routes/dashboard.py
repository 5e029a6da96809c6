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
import logging
from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, Query
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from app.api_models import AnalyzeRequest
from app.core.models import SolveConfig
from app.service import compute, figures
from app.service.deps import JobId, ServicesDep
from app.service.errors import ApiError, ErrorResponse, not_found
from app.service.models import Job
from app.service.repository import FigureJob, StoredInstance
from app.service.resources import resource_dir
from app.service.schemas import ANALYZE_EXAMPLES

STATIC_DIR = resource_dir("static")
VENDOR_SCRIPTS = ("plotly-2d", "plotly-3d")  # static/vendor/<name>.min.js
_CACHE_VENDOR = {"Cache-Control": "public, max-age=86400"}
_NO_CACHE = {"Cache-Control": "no-cache"}

router = APIRouter(tags=["dashboard"])
log = logging.getLogger("tensor_coord.api")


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
async def job_figure_index(services: ServicesDep, job_id: JobId) -> FigureIndex:
    """Opening a job's page asks for this first: the grid the page shows first (the final plans', else the last
    iteration's) is built meanwhile, so that it is ready when the page asks for it."""
    found = await _figure_job(services, job_id)
    instance = await _instance(services, found.job)
    summaries = await services.db(services.repository.list_iterations, job_id)
    if summaries:
        _start_building(services, found, instance, "final" if found.has_final_plans else str(summaries[-1].index))
    return FigureIndex(
        names=list(figures.FIGURE_NAMES),
        agent_colors=figures.agent_colors(instance.agent_ids),
        iterations=[summary.index for summary in summaries],
        final=found.has_final_plans,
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
    job_id: JobId,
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
    accept_encoding: Annotated[str, Header(include_in_schema=False)] = "",
) -> Response:
    """Plotly figure JSON built from what was stored (no analysis is recomputed); draw it with
    `Plotly.newPlot(div, figure)`. The grid figure carries animation frames named "0".."T" (one per timestep);
    above 100 agents, a `timeline` of every agent's moves instead, which the dashboard plays itself. The
    conflict heat map counts the exact conflicts of every stored iteration per cell. Built in a worker process,
    which reads only the parts of the stored analysis that the figure draws."""
    found = await _figure_job(services, job_id)
    job = found.job
    instance = await _instance(services, job)
    ids = instance.agent_ids
    if name not in figures.FIGURES:
        raise not_found(["path", "name"], f"no figure '{name}'; the figures are: {', '.join(figures.FIGURE_NAMES)}")
    if agent is not None and agent not in ids:
        raise ApiError(
            422,
            ["query", "agent"],
            f"no agent '{agent}' in job {job.id}; its agents are {', '.join(ids[:8])}{', ...' if len(ids) > 8 else ''}",
            "value_error",
        )
    try:
        compressed = await _figure_document(services, found, instance, name, iteration, agent)
    except figures.FigureError as exc:
        raise ApiError(422, ["path", "name"], str(exc), "figure_unavailable") from exc
    if "gzip" in accept_encoding.lower():
        headers = {"Content-Encoding": "gzip", "Vary": "Accept-Encoding"}
        return Response(compressed, media_type="application/json", headers=headers)
    plain = await asyncio.to_thread(gzip.decompress, compressed)
    return Response(plain, media_type="application/json", headers={"Vary": "Accept-Encoding"})


async def _figure_document(
    services, found: FigureJob, instance: StoredInstance, name: str, iteration: str | None, agent: str | None
) -> bytes:
    """The figure ``name`` of ``iteration`` (a number, 'final' or None for the last), encoded and compressed."""
    job = found.job
    spec = figures.FIGURES[name]
    highlighted = agent if spec.highlights else None
    repo = services.repository
    final = iteration == "final"
    selected = job.iterations_done + 1 if final else await _iteration_number(services, job, iteration)
    if final and not found.has_final_plans:
        raise not_found(["query", "iteration"], f"job {job.id} has no final plans yet")
    versions = await services.db(repo.iteration_versions, job.id)
    numbers = {(job.id, version): number for number, version in versions.items()}
    final_key = (job.id, f"final:{job.attempts}:{job.finished_at}:{job.analysis_status}")
    key = (final_key if final else (job.id, versions[selected])) if spec.analysis else None
    history = sorted((number, key) for key, number in numbers.items())
    summaries = await services.db(repo.list_iterations, job.id) if name == "convergence" else []
    arguments = (instance.document if spec.instance else b"", [s.model_dump(mode="json") for s in summaries])
    arguments += (job.repair if final else None, selected, highlighted)
    try:
        return await services.figures.run(key, compute.figure_to_gzip, name, key, history, {}, *arguments)
    except compute.FieldsMissing:  # the worker of this analysis has not read them yet
        wanted = compute.fields_to_read(name, highlighted, key, history)
        texts = await _stored_fields(services, job, wanted, {**numbers, final_key: None})
        return await services.figures.run(key, compute.figure_to_gzip, name, key, history, texts, *arguments)


def _start_building(services, found: FigureJob, instance: StoredInstance, iteration: str) -> None:
    """Build the grid of ``iteration`` in the background: its worker keeps it, and serves it when asked."""

    async def build() -> None:
        try:
            await _figure_document(services, found, instance, "grid", iteration, None)
        except (figures.FigureError, ApiError):  # the request for it will say why
            pass
        except Exception:
            log.exception("building the grid of job %s, iteration %s, ahead of its request", found.job.id, iteration)

    services.figures.start(build())


async def _figure_job(services, job_id: str) -> FigureJob:
    found = await services.db(services.repository.figure_job, job_id)
    if found is None:
        raise not_found(["path", "job_id"], f"no job with id '{job_id}'")
    return found


async def _instance(services, job: Job) -> StoredInstance:
    """The job's instance, kept by the figure pool after its first read."""
    key = (job.id, job.created_at.isoformat())
    found = await services.figures.instances.get(key, lambda: services.db(services.repository.job_instance, job.id))
    if found is None:
        raise not_found(["path", "job_id"], f"no job with id '{job.id}'")
    return found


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


async def _stored_fields(
    services, job: Job, wanted: list[tuple[str, str, str]], numbers: dict[tuple[str, str], int | None]
) -> dict[tuple[str, str, str], bytes]:
    """The ``wanted`` fields of stored analyses as JSON, read from the analyses (``numbers``: the iteration of
    each, None for the final plans'); a job finished before the analysis of its final plans was stored gets it
    computed once."""
    by_analysis: dict[tuple[str, str], list[str]] = {}
    for job_id, version, field in wanted:
        by_analysis.setdefault((job_id, version), []).append(field)
    texts = {}
    for key, names in by_analysis.items():
        found = await _analysis_fields(services, job, numbers[key], names)
        texts.update({(*key, name): text for name, text in found.items()})
    return texts


async def _analysis_fields(services, job: Job, number: int | None, names: list[str]) -> dict[str, bytes]:
    repo = services.repository
    texts = await services.db(repo.analysis_fields, job.id, number, names)
    if texts is None and number is None:
        full = await services.db(repo.get_job, job.id)
        if full.final_plans is None:
            raise not_found(["query", "iteration"], f"job {job.id} has no final plans")
        params = SolveConfig.model_validate(full.config).analysis_params().model_dump()
        document = await services.analysis.analyze_json(full.final_plans, full.instance, params, limits=None)
        await services.db(repo.store_final_analysis, job.id, document)
        texts = await services.db(repo.analysis_fields, job.id, number, names)
    if texts is None:
        raise not_found(["query", "iteration"], f"job {job.id} has no stored analysis of iteration {number}")
    return texts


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
