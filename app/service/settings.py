"""Service settings: one pydantic-settings class, read from ``TENSORCOORD_*`` environment variables.

The table of every setting with its default is ``docs/configuration.md``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from app.core.domain import MAX_AGENT_STEPS, MAX_AGENTS, MAX_GRID_CELLS, Limits
from app.core.plan_text import COMPACT_PLANS_ABOVE
from app.llm.profiles import read_environment
from app.llm.settings import LLMEnvironment
from app.service.db import is_postgresql, normalize_url

DEFAULT_DATABASE_URL = "sqlite:///tensor-coord.db"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TENSORCOORD_", extra="ignore")

    database_url: str = Field(
        default=DEFAULT_DATABASE_URL,
        description="SQLAlchemy URL; the default is the file tensor-coord.db in the working directory; "
        "a PostgreSQL URL selects the distributed shape (procrastinate workers)",
    )
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    max_concurrent_jobs: int = Field(
        default=2, ge=1, le=256, description="solves running at once (per server; per worker when distributed)"
    )
    max_queued_jobs: int = Field(default=10_000, ge=1, description="solves waiting; POST /solve gets 429 beyond")
    max_body_bytes: int = Field(default=4 * 1024 * 1024, ge=1024, description="request body limit (413 beyond)")
    max_grid_cells: int = Field(
        default=MAX_GRID_CELLS, ge=1, description="cells (width x height) of an instance's grid (422 beyond)"
    )
    max_agents: int = Field(default=MAX_AGENTS, ge=1, description="agents of an instance or a joint plan (422 beyond)")
    max_agent_steps: int = Field(
        default=MAX_AGENT_STEPS, ge=1, description="agents x horizon of an instance or a joint plan (422 beyond)"
    )
    compact_plans_above: int = Field(
        default=COMPACT_PLANS_ABOVE,
        ge=0,
        description="agents x timesteps above which a job's plans (GET /jobs/{id}, solve --json) come as "
        "run-length strings (docs/plans.md); GET /jobs/{id}/plans gives every form",
    )
    analysis_workers: int = Field(
        default=2, ge=0, le=64, description="processes for POST /analyze; 0 runs analyses in a thread"
    )
    analysis_timeout: float = Field(
        default=120.0, gt=0, le=3600, description="seconds one POST /analyze may compute before it is refused (422)"
    )
    api_key: SecretStr | None = Field(default=None, description="when set, requests need 'Authorization: Bearer <key>'")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="origins allowed by CORS, comma-separated; empty turns CORS off"
    )
    max_job_attempts: int = Field(
        default=3, ge=1, le=100, description="starts of one job (first run plus restarts after a crash) before it fails"
    )
    job_retry_after: float = Field(
        default=30.0,
        ge=1.0,
        le=3600.0,
        description="distributed: seconds without a heartbeat from a job's worker before another worker retries it",
    )
    llm_max_total_tokens: int | None = Field(
        default=None, ge=1, description="default of a solve's config.llm.max_total_tokens (per job; none: no cap)"
    )
    llm_max_cost_usd: float | None = Field(
        default=None, gt=0, description="default of a solve's config.llm.max_cost_usd (per job, US dollars)"
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    log_format: Literal["text", "json"] = Field(
        default="text", description="json: one JSON object per line, with the request id and the job id"
    )
    webhook_allow_private: bool = Field(
        default=False,
        description="allow callback URLs on loopback and private addresses (link-local and cloud metadata "
        "addresses stay refused)",
    )
    webhook_allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="callback URL hosts (names or addresses, comma-separated) allowed whatever they resolve to",
    )
    webhook_max_attempts: int = Field(default=6, ge=1, le=50, description="attempts per webhook, the first included")
    webhook_retry_delay: float = Field(
        default=10.0, gt=0, le=86400, description="seconds from a failed first attempt to the second"
    )
    webhook_backoff_factor: float = Field(
        default=3.0, ge=1.0, le=10.0, description="each later wait is this many times the one before"
    )
    webhook_timeout: float = Field(default=10.0, gt=0, le=300, description="seconds one webhook request may take")
    webhook_poll_interval: float = Field(
        default=1.0, gt=0, le=60, description="seconds between two looks for due webhooks"
    )

    @property
    def limits(self) -> Limits:
        """The size limits every instance and joint plan is checked against."""
        return Limits(self.max_grid_cells, self.max_agents, self.max_agent_steps)

    @property
    def llm(self) -> LLMEnvironment:
        """The LLM settings (``TENSORCOORD_LLM_*`` and the endpoint variables, :mod:`app.llm.settings`), read
        from the environment now: the server reads them when a job starts, so a change to its environment
        applies to the jobs started after it. A malformed variable raises ``ValueError`` naming it."""
        return read_environment()

    @property
    def distributed(self) -> bool:
        """A PostgreSQL database: jobs go through procrastinate to `tensor-coord worker` processes."""
        return is_postgresql(self.database_url)

    @field_validator("database_url")
    @classmethod
    def _psycopg_driver(cls, value: str) -> str:
        if not value.strip():
            return DEFAULT_DATABASE_URL
        try:
            make_url(value)
        except ArgumentError:
            raise ValueError(
                "not a database URL (e.g. sqlite:///tensor-coord.db or postgresql+psycopg://user:password@host/db)"
            ) from None
        return normalize_url(value)

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value):
        if isinstance(value, str):
            return [origin.strip() for origin in value.split(",") if origin.strip()]
        return value

    @field_validator("webhook_allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value):
        hosts = value.split(",") if isinstance(value, str) else value
        return [host.strip().strip("[]").lower() for host in hosts if host.strip()]

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value):
        return None if value == "" else value
