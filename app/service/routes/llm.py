"""GET /llm/profiles: the LLM profiles a solve may name (``config.llm.profile``), without keys."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter

from app.api_models import LLMProfilePublic, LLMProfilesPublic
from app.llm.profiles import load_profiles

router = APIRouter(prefix="/llm", tags=["llm"])


@router.get("/profiles", operation_id="list_llm_profiles", response_model=LLMProfilesPublic, summary="The LLM profiles")
async def list_profiles() -> LLMProfilesPublic:
    """Names, kinds, models, prices and limits of the profiles of `TENSORCOORD_LLM_PROFILES` (without it, the
    one `default` profile the server's variables make). Never a key, nor the name of a key's variable."""
    profiles = await asyncio.to_thread(load_profiles)
    return LLMProfilesPublic(
        data=[LLMProfilePublic(**p.public()) for p in profiles.items.values()],
        default=profiles.default.name,
        source="file" if profiles.source else "environment",
    )
