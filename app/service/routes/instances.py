"""Instance import: MovingAI benchmark ``.map`` + ``.scen`` files."""

from __future__ import annotations

import asyncio
from pathlib import PurePath
from typing import Annotated, Any

from fastapi import APIRouter, File, Form, UploadFile

from app.core.instances import MAX_IMPORT_PICKUPS, movingai_name, parse_movingai
from app.service.deps import ServicesDep
from app.service.errors import ApiError

router = APIRouter(prefix="/instances", tags=["instances"])


async def _text(upload: UploadFile, field: str) -> str:
    try:
        return (await upload.read()).decode("utf-8")
    except UnicodeDecodeError as exc:
        problem = f"not a UTF-8 text file ({exc.reason} at byte {exc.start})"
        raise ApiError(422, ["body", field], problem, "value_error") from None


@router.post(
    "/movingai",
    operation_id="import_movingai",
    response_model=dict[str, Any],
    summary="Import a MovingAI map and scenario",
)
async def import_movingai(
    services: ServicesDep,
    map_file: Annotated[UploadFile, File(alias="map", description="the .map file")],
    scen_file: Annotated[UploadFile, File(alias="scen", description="the .scen file")],
    agents: Annotated[int, Form(ge=1, description="take the scenario's first K agents (at most the agent limit)")],
    horizon: Annotated[int | None, Form(ge=1, description="T; default derived (see docs)")] = None,
    pickups: Annotated[
        int,
        Form(
            ge=0,
            le=MAX_IMPORT_PICKUPS,
            description="random pickups added per agent, from "
            "the cells its start reaches; the derived T then counts the whole task",
        ),
    ] = 0,
    seed: Annotated[int, Form(ge=0, le=2**31 - 1, description="the seed of the pickups drawn")] = 0,
) -> dict[str, Any]:
    """The instance JSON of the first `agents` rows of the scenario on the map, ready for `POST /solve`."""
    map_text = await _text(map_file, "map")
    scen_text = await _text(scen_file, "scen")
    # named as the command names it
    name = movingai_name(PurePath(scen_file.filename).stem[:160], agents, pickups, seed) if scen_file.filename else None
    instance = await asyncio.to_thread(
        parse_movingai,
        map_text,
        scen_text,
        agents,
        horizon,
        name=name,
        pickups=pickups,
        seed=seed,
        limits=services.settings.limits,
    )
    return instance.to_json()
