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

A profile becomes the LLM settings (:class:`app.llm.settings.LLMEnvironment`) of the solves that name it
(:meth:`Profile.environment`): its fields stand in for the ``TENSORCOORD_LLM_*`` and endpoint variables, a
solve's ``config.llm`` fields still beat them. Without a file, the process' variables make one profile named
``default``. A solve that names no profile gets ``default`` if the file has one, else the file's first profile.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.llm.settings import ENV_PREFIX, LLMEnvironment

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

    def environment(self, base: LLMEnvironment) -> LLMEnvironment:
        """The LLM settings of a solve with this profile: ``base`` (the server's) with the profile's endpoint,
        key (from ``base.keys``), model and settings instead of the server's; the server's timeout, retries,
        concurrency and, where the profile sets none, its request limits stay."""
        key = base.keys.get(self.api_key_env) if self.api_key_env else None
        update: dict[str, Any] = {
            "model": self.deployment or self.model if self.kind == "azure" else self.model,
            "temperature": self.temperature,
            "max_completion_tokens": self.max_completion_tokens,
            "reasoning_effort": self.reasoning_effort,
            "structured_output": self.structured_output,
            "style": None,
            "base_url": None if self.kind == "azure" else self.base_url,
            "api_key": None if self.kind == "azure" else key,
            "organization": None,
            "project": None,
            "azure_endpoint": self.base_url if self.kind == "azure" else None,
            "azure_api_key": key if self.kind == "azure" else None,
            "api_version": self.api_version if self.kind == "azure" else None,
            "budget_name": self.name,
        }
        for field in ("max_in_flight", "requests_per_minute", "tokens_per_minute"):
            if getattr(self, field) is not None:  # else the server's limit
                update[field] = getattr(self, field)
        return base.model_copy(update=update)

    def missing_key(self, keys: Mapping[str, Any]) -> str | None:
        """What is missing to send a request with this profile (``keys``: the key variables that are set), or None."""
        if self.api_key_env and self.api_key_env not in keys:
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


@dataclass(frozen=True)
class Selection:
    """The profile a solve runs with and the LLM settings its planner reads."""

    profile: Profile
    environment: LLMEnvironment
    from_file: bool


def environment_profiles(environment: LLMEnvironment) -> Profiles:
    """The profiles of ``environment.profiles``, or the one ``default`` profile its variables make."""
    if environment.profiles is None:
        variables = {
            "OPENAI_BASE_URL": environment.base_url or "",
            "AZURE_OPENAI_ENDPOINT": environment.azure_endpoint or "",
            "OPENAI_API_VERSION": environment.api_version or "",
            "TENSORCOORD_LLM_MODEL": environment.model or "",
        }
        return Profiles({DEFAULT_PROFILE: profile_from_variables(variables)})
    return Profiles(read_profiles_file(environment.profiles), source=environment.profiles)


def select_profile(name: str | None, environment: LLMEnvironment) -> Selection:
    """The profile ``name`` (None: the default one) of the profiles ``environment`` gives, and the settings its
    planner reads: without a file, ``environment`` as it is; with one, the profile's fields instead of the
    endpoint and model settings (:meth:`Profile.environment`). Raises ``KeyError`` for an unknown name,
    :class:`ProfileError` for a bad file."""
    profiles = environment_profiles(environment)
    profile = profiles.get(name)
    if profiles.source is None:
        return Selection(profile, environment, from_file=False)
    return Selection(profile, profile.environment(environment), from_file=True)


def check_solve_profile(planner: str, name: str | None, variables: Mapping[str, str] | None = None) -> str:
    """The planner kind a solve with ``config.planner`` and ``config.llm.profile`` runs: a named profile (or,
    with a profiles file, the default profile for an LLM planner) decides it. Raises ``KeyError`` for an
    unknown profile and ``ValueError`` when ``planner`` names another LLM kind than the profile's."""
    if name is None and planner == "builtin":
        return planner
    profiles = load_profiles(os.environ if variables is None else variables)
    profile = profiles.get(name)
    if name is None and profiles.source is None:
        return planner
    kind = profile.kind
    if planner not in ("builtin", kind):
        raise ValueError(f"planner {planner!r} does not match profile {profile.name!r}, of kind {kind!r}")
    return kind


def read_environment(budget_directory: str | None = None) -> LLMEnvironment:
    """The LLM settings of this process' environment, now, with the keys the profiles file names (replay needs
    none: a missing one is an error only when a request is sent). A malformed variable raises ``ValueError``
    naming it."""
    keys = {name: os.environ[name] for name in sorted(key_variables()) if os.environ.get(name, "").strip()}
    try:
        return LLMEnvironment(budget_directory=budget_directory, keys=keys)
    except ValidationError as exc:
        err = exc.errors()[0]
        name = str(err["loc"][0]) if err["loc"] else "*"
        if not name.isupper():  # a field's name: its variable
            name = ENV_PREFIX + name.upper()
        if name == f"{ENV_PREFIX}MAX_COMPLETION_TOKENS":
            name += f" (or {ENV_PREFIX}MAX_TOKENS)"
        raise ValueError(f"{name}: {err['msg']} (got {err.get('input')!r})") from None
