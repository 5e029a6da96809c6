"""LLM profiles: named endpoints, models, prices and limits, so that one server can compare several.

``TENSORCOORD_LLM_PROFILES`` is the path of a TOML file of ``[profiles.NAME]`` tables::

    [profiles.gpt4o]
    kind = "openai"                      # or "azure"
    model = "gpt-4o"
    api_key_env = "OPENAI_API_KEY"       # the variable that holds the key; keys are never in the file
    price_input_per_mtok = 2.5           # US dollars per million tokens
    price_cached_input_per_mtok = 1.25
    price_output_per_mtok = 10.0
    max_in_flight = 8

    [profiles.local]
    kind = "openai"
    base_url = "http://127.0.0.1:8080/v1"
    model = "qwen2.5-7b-instruct"

A profile becomes the LLM environment of the solves that name it (:meth:`Profile.environment`): its fields
stand in for the ``TENSORCOORD_LLM_*`` and endpoint variables, a solve's ``config.llm`` fields still beat
them. Without a file, the process' variables make one profile named ``default``. A solve that names no
profile gets ``default`` if the file has one, else the file's first profile.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

PROFILES_VARIABLE = "TENSORCOORD_LLM_PROFILES"
DEFAULT_PROFILE = "default"
NAME_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"


class ProfileError(ValueError):
    """A profiles file that cannot be used; the message is one line naming the file, the profile and the field."""


class Prices(BaseModel):
    """US dollars per million tokens. Cached input tokens are charged at the input price when no cached price
    is given."""

    model_config = ConfigDict(frozen=True)

    input_per_mtok: float = Field(ge=0)
    output_per_mtok: float = Field(ge=0)
    cached_input_per_mtok: float | None = Field(default=None, ge=0)

    def cost_usd(self, prompt_tokens: int, completion_tokens: int, cached_tokens: int = 0) -> float:
        """(prompt - cached) x input + cached x cached price + completion x output; ``prompt_tokens`` include
        the cached ones (as OpenAI reports them) and reasoning tokens are completion tokens."""
        cached = min(cached_tokens, prompt_tokens)
        cached_price = self.input_per_mtok if self.cached_input_per_mtok is None else self.cached_input_per_mtok
        dollars = (
            (prompt_tokens - cached) * self.input_per_mtok
            + cached * cached_price
            + completion_tokens * self.output_per_mtok
        )
        return dollars / 1_000_000


class Profile(BaseModel):
    """One ``[profiles.NAME]`` table. Holds no key: ``api_key_env`` names the variable that holds it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=NAME_PATTERN)
    kind: Literal["openai", "azure"] = "openai"
    base_url: str | None = Field(default=None, min_length=1, description="azure: the resource endpoint")
    model: str = Field(min_length=1, description="the model (azure: the deployment when none is given)")
    api_version: str | None = Field(default=None, min_length=1, description="azure only, required there")
    deployment: str | None = Field(default=None, min_length=1, description="azure only; default: the model")
    api_key_env: str | None = Field(default=None, pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    temperature: float | None = Field(default=None, ge=0.0, le=2.0)
    max_completion_tokens: int | None = Field(default=None, ge=16, le=32768)
    reasoning_effort: Literal["minimal", "low", "medium", "high"] | None = None
    structured_output: bool | None = None
    price_input_per_mtok: float | None = Field(default=None, ge=0)
    price_cached_input_per_mtok: float | None = Field(default=None, ge=0)
    price_output_per_mtok: float | None = Field(default=None, ge=0)
    max_in_flight: int | None = Field(default=None, ge=1)
    requests_per_minute: int | None = Field(default=None, ge=1)
    tokens_per_minute: int | None = Field(default=None, ge=1)

    def problem(self) -> tuple[str, str] | None:
        """What the fields say together that is wrong, as (field, message), or None."""
        if self.kind == "azure":
            if self.base_url is None:
                return "base_url", "an azure profile needs the resource endpoint"
            if self.api_version is None:
                return "api_version", "an azure profile needs the API version"
        elif self.api_version is not None or self.deployment is not None:
            return ("api_version" if self.api_version is not None else "deployment"), "only an azure profile takes it"
        priced = [self.price_input_per_mtok is not None, self.price_output_per_mtok is not None]
        if any(priced) and not all(priced):
            missing = "price_output_per_mtok" if priced[0] else "price_input_per_mtok"
            return missing, "give both the input and the output price, or neither"
        if self.price_cached_input_per_mtok is not None and not all(priced):
            return "price_input_per_mtok", "a cached price needs the input and output prices"
        return None

    @property
    def prices(self) -> Prices | None:
        if self.price_input_per_mtok is None or self.price_output_per_mtok is None:
            return None
        return Prices(
            input_per_mtok=self.price_input_per_mtok,
            output_per_mtok=self.price_output_per_mtok,
            cached_input_per_mtok=self.price_cached_input_per_mtok,
        )

    def public(self) -> dict:
        """What ``GET /llm/profiles`` shows: everything but the key variable's name and any key."""
        return self.model_dump(exclude={"api_key_env"})

    def variables(self, environ: Mapping[str, str]) -> dict[str, str]:
        """The LLM variables this profile stands for (``TENSORCOORD_LLM_*`` and the SDK's endpoint ones), the key
        read from ``environ`` when the profile names its variable and it is set there."""
        out = {"TENSORCOORD_LLM_MODEL": self.deployment or self.model if self.kind == "azure" else self.model}
        for field in ("temperature", "max_completion_tokens", "reasoning_effort", "structured_output"):
            value = getattr(self, field)
            if value is not None:
                out[f"TENSORCOORD_LLM_{field.upper()}"] = str(value).lower() if isinstance(value, bool) else str(value)
        if self.max_completion_tokens is not None:  # the name the planner reads today
            out["TENSORCOORD_LLM_MAX_TOKENS"] = str(self.max_completion_tokens)
        for field in ("max_in_flight", "requests_per_minute", "tokens_per_minute"):
            if getattr(self, field) is not None:  # else the server's limit
                out[f"TENSORCOORD_LLM_{field.upper()}"] = str(getattr(self, field))
        key = environ.get(self.api_key_env, "").strip() if self.api_key_env else ""
        if self.kind == "azure":
            out.update(AZURE_OPENAI_ENDPOINT=self.base_url, OPENAI_API_VERSION=self.api_version)
            if key:
                out["AZURE_OPENAI_API_KEY"] = key
        else:
            if self.base_url:
                out["OPENAI_BASE_URL"] = self.base_url
            if key:
                out["OPENAI_API_KEY"] = key
        return out

    def missing_key(self, environ: Mapping[str, str]) -> str | None:
        """What is missing to send a request with this profile, or None."""
        if self.api_key_env and not environ.get(self.api_key_env, "").strip():
            return f"profile {self.name!r}: the variable {self.api_key_env} that holds its key is not set"
        return None


@dataclass(frozen=True)
class Profiles:
    """The profiles a process knows, in file order, and where they came from (``None``: the variables)."""

    items: dict[str, Profile]
    source: str | None = None

    @property
    def names(self) -> list[str]:
        return list(self.items)

    @property
    def default(self) -> Profile:
        return self.items.get(DEFAULT_PROFILE) or next(iter(self.items.values()))

    def get(self, name: str | None) -> Profile:
        """The profile ``name`` (None: the default one); raises ``KeyError`` with a message listing the names."""
        if name is None:
            return self.default
        if name not in self.items:
            raise KeyError(f"unknown profile {name!r}; the profiles are: {', '.join(self.names)}")
        return self.items[name]


def load_profiles(environ: Mapping[str, str] | None = None) -> Profiles:
    """The profiles of ``TENSORCOORD_LLM_PROFILES`` (default: this process' environment), or the one
    ``default`` profile made from the variables when it is not set. Raises :class:`ProfileError`."""
    environ = os.environ if environ is None else environ
    path = environ.get(PROFILES_VARIABLE, "").strip()
    if not path:
        return Profiles({DEFAULT_PROFILE: profile_from_variables(environ)})
    return Profiles(read_profiles_file(path), source=path)


def read_profiles_file(path: str) -> dict[str, Profile]:
    """Every profile of the file, validated; :class:`ProfileError` names the file, the profile and the field."""
    try:
        with open(path, "rb") as file:
            document = tomllib.load(file)
    except OSError as exc:
        raise ProfileError(f"{PROFILES_VARIABLE}={path}: cannot read the file: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None
    tables = document.get("profiles")
    if not isinstance(tables, dict) or not tables:
        raise ProfileError(f"{path}: no [profiles.NAME] table")
    unknown = sorted(set(document) - {"profiles"})
    if unknown:
        raise ProfileError(f"{path}: unknown top-level key {unknown[0]!r} (expected only [profiles.NAME] tables)")
    return {name: _profile(path, name, table) for name, table in tables.items()}


def _profile(path: str, name: str, table) -> Profile:
    where = f"{path}: profile {name!r}"
    if not isinstance(table, dict):
        raise ProfileError(f"{where}: is not a table")
    if "name" in table:
        raise ProfileError(f"{where}: field 'name': the name is the table's, [profiles.{name}]")
    try:
        profile = Profile(name=name, **table)
    except ValidationError as exc:
        error = exc.errors()[0]
        field = ".".join(str(part) for part in error["loc"]) or "name"
        message = error["msg"].removeprefix("Value error, ")
        if error["type"] == "missing":
            message = "is required"
        elif error["type"] == "extra_forbidden":
            message = "is not a profile field"
        raise ProfileError(f"{where}: field {field!r}: {message}") from None
    problem = profile.problem()
    if problem is not None:
        raise ProfileError(f"{where}: field {problem[0]!r}: {problem[1]}")
    return profile


def profile_from_variables(environ: Mapping[str, str]) -> Profile:
    """The ``default`` profile of a process without a profiles file: the endpoint and model its variables give
    (azure when ``AZURE_OPENAI_ENDPOINT`` is set and ``OPENAI_BASE_URL`` is not). No prices: cost is unknown."""

    def get(name: str) -> str | None:
        return environ.get(name, "").strip() or None

    azure = get("AZURE_OPENAI_ENDPOINT") is not None and get("OPENAI_BASE_URL") is None
    return Profile.model_construct(
        name=DEFAULT_PROFILE,
        kind="azure" if azure else "openai",
        base_url=get("AZURE_OPENAI_ENDPOINT") if azure else get("OPENAI_BASE_URL"),
        model=get("TENSORCOORD_LLM_MODEL"),
        api_version=get("OPENAI_API_VERSION") if azure else None,
        deployment=None,
        api_key_env=None,
        **{
            field: None
            for field in Profile.model_fields
            if field not in {"name", "kind", "base_url", "model", "api_version", "deployment", "api_key_env"}
        },
    )


def key_variables(environ: Mapping[str, str] | None = None) -> set[str]:
    """The variables the profiles file names as holding keys (none without a file, or with a bad one: the
    process' start reports that)."""
    try:
        profiles = load_profiles(environ)
    except ProfileError:
        return set()
    return {p.api_key_env for p in profiles.items.values() if p.api_key_env}


# The variables a profile from the file replaces: the endpoint, its key and the model's settings. The server's
# timeout, retries, concurrency and, where a profile sets none, its request limits stay.
_REPLACED = {
    "TENSORCOORD_LLM_MODEL",
    "TENSORCOORD_LLM_TEMPERATURE",
    "TENSORCOORD_LLM_MAX_TOKENS",
    "TENSORCOORD_LLM_MAX_COMPLETION_TOKENS",
    "TENSORCOORD_LLM_REASONING_EFFORT",
    "TENSORCOORD_LLM_STRUCTURED_OUTPUT",
}


@dataclass(frozen=True)
class Selection:
    """The profile a solve runs with and the LLM variables its planner reads."""

    profile: Profile
    variables: dict[str, str]
    from_file: bool


def select_profile(name: str | None, variables: Mapping[str, str]) -> Selection:
    """The profile ``name`` (None: the default one) of the profiles ``variables`` give, and the variables its
    planner reads: without a file, ``variables`` as they are; with one, the profile's fields instead of the
    endpoint and model variables. Raises ``KeyError`` for an unknown name, :class:`ProfileError` for a bad file."""
    profiles = load_profiles(variables)
    profile = profiles.get(name)
    if profiles.source is None:
        return Selection(profile, dict(variables), from_file=False)
    kept = {
        variable: value
        for variable, value in variables.items()
        if variable not in _REPLACED and not variable.startswith(("OPENAI_", "AZURE_OPENAI_"))
    }
    return Selection(profile, {**kept, **profile.variables(variables)}, from_file=True)


def check_solve_profile(planner: str, name: str | None, variables: Mapping[str, str] | None = None) -> str:
    """The planner kind a solve with ``config.planner`` and ``config.llm.profile`` runs: a named profile (or,
    with a profiles file, the default profile for an LLM planner) decides it. Raises ``KeyError`` for an
    unknown profile and ``ValueError`` when ``planner`` names another LLM kind than the profile's."""
    if name is None and planner == "builtin":
        return planner
    selection = select_profile(name, os.environ if variables is None else variables)
    if name is None and not selection.from_file:
        return planner
    kind = selection.profile.kind
    if planner not in ("builtin", kind):
        raise ValueError(f"planner {planner!r} does not match profile {selection.profile.name!r}, of kind {kind!r}")
    return kind
