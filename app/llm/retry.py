"""How long an HTTP response asks to wait before the next request; stdlib only, so that the Python client
shares it without loading the LLM adapter."""

from __future__ import annotations

import time
from collections.abc import Mapping
from email.utils import parsedate_to_datetime


def retry_after_seconds(headers: Mapping[str, str]) -> float | None:
    """How long a response asks to wait: ``retry-after-ms`` (OpenAI), or ``Retry-After`` in seconds or as a
    date; None when it does not say. ``headers`` must look names up regardless of case (httpx's do)."""
    millis = headers.get("retry-after-ms")
    if millis:
        try:
            return float(millis) / 1000
        except ValueError:
            pass
    value = headers.get("retry-after")
    if not value:
        return None
    try:
        return float(value)
    except ValueError:
        pass
    try:
        return parsedate_to_datetime(value).timestamp() - time.time()
    except (TypeError, ValueError):
        return None
