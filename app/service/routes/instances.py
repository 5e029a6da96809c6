"""Instance import: MovingAI benchmark ``.map`` + ``.scen`` files."""

from __future__ import annotations

import asyncio
from pathlib import PurePath
from typing import Annotated, Any

from fastapi import APIRouter, File, Form, UploadFile

from app.core.domain import MAX_AGENTS, MAX_HORIZON
from app.core.instances import parse_movingai

from ..errors import ApiError

router = APIRouter(prefix="/instances", tags=["instances"])


async def _text(upload: UploadFile, field: str) -> str:
    try:
        return (await upload.read()).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ApiError(422, ["body", field], f"not a UTF-8 text file ({exc.reason} at byte {exc.start})", "value_error")


@router.post("/movingai", response_model=dict[str, Any], summary="Import a MovingAI map and scenario")
async def import_movingai(
    map_file: Annotated[UploadFile, File(alias="map", description="the .map file")],
    scen_file: Annotated[UploadFile, File(alias="scen", description="the .scen file")],
    agents: Annotated[int, Form(ge=1, le=MAX_AGENTS, description="take the scenario's first K agents")],
    horizon: Annotated[int | None, Form(ge=1, le=MAX_HORIZON, description="T; default derived (see docs)")] = None,
) -> dict[str, Any]:
    """The instance JSON of the first `agents` rows of the scenario on the map, ready for `POST /solve`."""
    map_text = await _text(map_file, "map")
    scen_text = await _text(scen_file, "scen")
    name = f"{PurePath(scen_file.filename).stem[:180]}-k{agents}" if scen_file.filename else None  # as the command does
    instance = await asyncio.to_thread(parse_movingai, map_text, scen_text, agents, horizon, name=name)
    return instance.to_json()
