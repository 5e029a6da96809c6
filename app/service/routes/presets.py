"""The paper's five configurations as seeded presets."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query

from app.api_models import PresetInfo
from app.core.domain import DomainError
from app.core.instances import PRESET_SPECS, preset
from app.service.errors import ErrorResponse, not_found

router = APIRouter(prefix="/presets", tags=["presets"])


@router.get("", operation_id="list_presets", response_model=list[PresetInfo], summary="The presets")
async def list_presets() -> list[PresetInfo]:
    return [
        PresetInfo(
            name=name,
            description=spec.describe(),
            agents=spec.agents,
            grid_size=spec.size,
            packages=spec.packages,
            horizon=spec.horizon,
            obstacles=spec.obstacles,
            link=f"/presets/{name}",
        )
        for name, spec in PRESET_SPECS.items()
    ]


@router.get(
    "/{name}",
    operation_id="get_preset",
    response_model=dict[str, Any],
    responses={404: {"model": ErrorResponse, "description": "no such preset"}},
    summary="A preset's instance for a seed",
)
async def get_preset(
    name: Annotated[str, Path(max_length=64)], seed: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0
) -> dict[str, Any]:
    """The instance JSON (docs/domain.md); the same name and seed always give the same instance."""
    if name not in PRESET_SPECS:
        raise not_found(["path", "name"], f"'{name}' is not a preset (known: {', '.join(PRESET_SPECS)})")
    try:
        instance = await asyncio.to_thread(preset, name, seed)
    except DomainError as exc:
        raise not_found(["query", "seed"], exc.message) from exc
    return instance.to_json()
