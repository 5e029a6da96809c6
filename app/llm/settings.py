"""The LLM settings of a process: one pydantic-settings object, read from ``TENSORCOORD_LLM_*`` and the SDK's
own endpoint variables (``OPENAI_API_KEY``, ``OPENAI_BASE_URL``, the Azure ones).

The service reads it when a job starts (``Settings.llm``) and hands it to the job's solve process; the CLI
reads it once. A solve's ``config.llm`` (:class:`app.core.models.LLMSettings`) beats these variables field by
field, and they beat the defaults that follow from the model's name (:func:`resolve`). The table of every
setting is in docs/configuration.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.core.models import LLMSettings

ENV_PREFIX = "TENSORCOORD_LLM_"
Style = Literal["openai", "azure", "compatible"]
ReasoningEffort = Literal["minimal", "low", "medium", "high"]

PAPER_TEMPERATURE = 0.2
DEFAULT_TIMEOUT = 60.0
DEFAULT_RETRIES = 2
DEFAULT_CONCURRENCY = 8
DEFAULT_TOKEN_CAP = 16384


def _endpoint_variable(name: str):
    return Field(default=None, validation_alias=AliasChoices(name))


class LLMEnvironment(BaseSettings):
    """Every LLM setting of the environment; ``None`` where a variable is not set. Holds the credentials:
    never store it. ``budget_directory``, when set, is the request budget and the adaptation memory shared by
    every planner given it, in whatever process (:mod:`app.llm.budget`, :mod:`app.llm.adaptations`)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", populate_by_name=True, frozen=True)

    model: str | None = None
    temperature: float | None = Field(default=None, ge=0.0, le=2.0)
    max_completion_tokens: int | None = Field(
        default=None,
        ge=16,
        le=200_000,
        validation_alias=AliasChoices(f"{ENV_PREFIX}MAX_COMPLETION_TOKENS", f"{ENV_PREFIX}MAX_TOKENS"),
    )
    max_completion_tokens_cap: int = Field(default=DEFAULT_TOKEN_CAP, ge=16, le=200_000)
    reasoning_effort: ReasoningEffort | None = None
    structured_output: bool | None = None
    style: Literal["openai", "compatible"] | None = None
    timeout: float | None = Field(default=None, gt=0, le=600)
    retries: int | None = Field(default=None, ge=0, le=10)
    concurrency: int | None = Field(default=None, ge=1, le=256)
    max_in_flight: int = Field(default=16, ge=0, description="0: no limit")
    requests_per_minute: int = Field(default=0, ge=0, description="0: no limit")
    tokens_per_minute: int = Field(default=0, ge=0, description="0: no limit")
    budget_directory: str | None = None
    budget_database: str | None = None  # distributed: the PostgreSQL database (libpq URL) that holds the budget
    budget_name: str = "default"  # the budget's name there: one per LLM profile
    profiles: str | None = None  # TENSORCOORD_LLM_PROFILES: the path of the profiles file (app.llm.profiles)
    # the values of the variables the profiles file names as holding keys (api_key_env), read with the rest
    keys: dict[str, SecretStr] = Field(default_factory=dict)

    api_key: SecretStr | None = _endpoint_variable("OPENAI_API_KEY")
    base_url: str | None = _endpoint_variable("OPENAI_BASE_URL")
    organization: str | None = _endpoint_variable("OPENAI_ORG_ID")
    project: str | None = _endpoint_variable("OPENAI_PROJECT_ID")
    azure_endpoint: str | None = _endpoint_variable("AZURE_OPENAI_ENDPOINT")
    azure_api_key: SecretStr | None = _endpoint_variable("AZURE_OPENAI_API_KEY")
    api_version: str | None = _endpoint_variable("OPENAI_API_VERSION")

    @field_validator("*", mode="before")
    @classmethod
    def _blank_is_unset(cls, value):
        return None if isinstance(value, str) and not value.strip() else value


# ---------------------------------------------------------------- what a model name says

REASONING_FAMILIES = ("o1", "o3", "o4", "gpt-5 and later")  # the families is_reasoning_model knows


def is_reasoning_model(model: str) -> bool:
    """OpenAI's reasoning models by name: o1, o3, o4 (and later o-series), gpt-5 and later (``gpt-5-mini``,
    ``gpt-6``, ...); a path prefix (``openai/o3``) is ignored. They take ``max_completion_tokens``, no
    ``temperature`` but the default, and spend hidden reasoning tokens."""
    import re

    name = model.rsplit("/", 1)[-1].lower()
    if re.match(r"o[1-9]\d*(?:$|[-_.])", name):
        return True
    gpt = re.match(r"gpt-(\d+)", name)
    return bool(gpt) and int(gpt.group(1)) >= 5


@dataclass(frozen=True)
class ResolvedLLM:
    """Every setting one planner uses, resolved (:func:`resolve`)."""

    model: str
    style: Style
    reasoning: bool
    temperature: float | None  # None: not sent
    max_completion_tokens: int | None  # None: the budget follows from the answer's size
    token_cap: int
    reasoning_effort: ReasoningEffort | None
    structured_output: bool
    timeout: float
    retries: int
    concurrency: int


def endpoint_style(kind: str, base_url: str | None, declared: str | None) -> Style:
    """``azure`` for the azure planner; ``openai`` with no base URL or the host api.openai.com; any other base
    URL is ``compatible`` (vLLM, Ollama, llama.cpp), unless ``TENSORCOORD_LLM_STYLE`` declares its style."""
    if kind == "azure":
        return "azure"
    if declared is not None:
        return declared  # type: ignore[return-value]
    if base_url is None:
        return "openai"
    from urllib.parse import urlsplit

    host = (urlsplit(base_url).hostname or "").lower()
    return "openai" if host == "api.openai.com" else "compatible"


def resolve(kind: str, overrides: LLMSettings | None, environment: LLMEnvironment) -> ResolvedLLM:
    """The settings of one solve: a field of ``overrides`` (``config.llm``) beats the environment's, which
    beats the default that follows from the model's name. ``model`` may be missing: the caller says so."""
    overrides = overrides or LLMSettings()

    def pick(name: str):
        value = getattr(overrides, name, None)
        return getattr(environment, name) if value is None else value

    model = pick("model") or ""
    style = endpoint_style(kind, environment.base_url, pick("style"))
    reasoning = bool(model) and is_reasoning_model(model)
    temperature = pick("temperature")
    structured = pick("structured_output")
    return ResolvedLLM(
        model=model,
        style=style,
        reasoning=reasoning,
        temperature=None if reasoning else (PAPER_TEMPERATURE if temperature is None else temperature),
        max_completion_tokens=pick("max_completion_tokens"),
        token_cap=environment.max_completion_tokens_cap,
        reasoning_effort=pick("reasoning_effort"),
        structured_output=(style != "compatible") if structured is None else structured,
        timeout=pick("timeout") or DEFAULT_TIMEOUT,
        retries=DEFAULT_RETRIES if pick("retries") is None else pick("retries"),
        concurrency=pick("concurrency") or DEFAULT_CONCURRENCY,
    )
