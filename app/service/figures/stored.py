"""A stored analysis as the figures read it: only the fields a figure draws, each decoded from its JSON text.

At 10,000 agents a stored Analysis is tens of megabytes of JSON, nearly all of it three agents x timesteps
fields (``actions``, ``positions``, ``rho``); validating it whole took seconds. The figures read the fields they
draw (``FigureSpec.reads``), and those three go straight from their text into numpy arrays, with no Python
list per agent or timestep. The other fields are validated as the Analysis model types them.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import warnings
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np
import orjson
from pydantic import TypeAdapter

from app.core.domain import ACTION_INDEX, ACTIONS, Agent, Grid, Instance
from app.core.models import Analysis

# the fields every figure reads: the agents, the sizes and the parameters, and whether there is a CP part
BASE_READS = ("agent_ids", "n_agents", "horizon", "params", "cp_search", "cp_rank_message")

_BRACKETS_AND_COMMAS = bytes.maketrans(b"[],", b"   ")


def _numbers(text: bytes, dtype: type) -> np.ndarray | None:
    """The numbers of a nested JSON array of numbers, flat; None when it holds anything else (such as null)."""
    spaced = text.translate(_BRACKETS_AND_COMMAS)
    if not spaced.strip():
        return np.zeros(0, dtype=dtype)  # numpy reads one number from nothing
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # numpy warns, and stops, at what is not a number
        try:
            return np.fromstring(spaced, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def _positions(text: bytes, n: int) -> np.ndarray | None:
    """(N, T+1, 2) int32 cells."""
    if text == b"null":
        return None
    flat = _numbers(text, np.int32)
    if flat is None:
        flat = np.asarray(orjson.loads(text), dtype=np.int32)
    return flat.reshape(n, -1, 2)


@contextlib.contextmanager
def garbage_collector_held() -> Iterator[None]:
    """The garbage collector held meanwhile: it would walk the many new lists and objects of a figure's data again
    and again (a third of the time of a 10,000-agent grid's first build); they are freed as usual, and cycles
    among them are collected once it is back."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collecting:
            gc.enable()


def _loads(text: bytes) -> Any:
    with garbage_collector_held():
        return orjson.loads(text)


def _rho(text: bytes, n: int) -> np.ndarray:
    """(N, T) floats (a JSON null, for a NaN, as NaN): orjson reads floats faster than numpy's text parser."""
    return np.array(_loads(text), dtype=np.float64).reshape(n, -1)


_ACTION_CODES = [(orjson.dumps(action), str(ACTION_INDEX[action]).encode()) for action in ACTIONS]


def _actions(text: bytes, n: int) -> np.ndarray:
    """(N, T) action indices: each action name becomes its index, one digit, and the digits are read as bytes."""
    for quoted, code in _ACTION_CODES:
        text = text.replace(quoted, code)
    digits = text.translate(None, b"[], ")
    if not digits.isdigit() and digits:
        raise ValueError("the stored actions are not lists of action names")
    return (np.frombuffer(digits, dtype=np.uint8) - ord("0")).astype(np.int64).reshape(n, -1)


_ARRAYS = {"positions": _positions, "rho": _rho, "actions": _actions}
ARRAY_FIELDS = frozenset(_ARRAYS)  # decoded into arrays: their decoding needs the number of agents


@functools.cache
def _adapter(name: str) -> TypeAdapter:
    return TypeAdapter(Analysis.model_fields[name].annotation)


def decode_field(name: str, text: bytes, n_agents: int) -> Any:
    """One stored Analysis field from its JSON text: as the model types it, or a numpy array for the three
    agents x timesteps fields (``n_agents`` rows)."""
    if name in _ARRAYS:
        return _ARRAYS[name](text, n_agents)
    return _adapter(name).validate_json(text)


def stored_analysis(fields: dict[str, Any]) -> Any:
    """An analysis holding only ``fields`` (decoded): what the builders read of an Analysis, where reading a
    field the figure did not ask for raises AttributeError instead of giving a default."""
    return SimpleNamespace(**fields)


_AGENTS = TypeAdapter(tuple[Agent, ...])


def stored_instance(document: bytes) -> Instance:
    """A stored job's instance from its JSON, as ``Instance.to_json`` wrote it once the instance was checked:
    typed as the models type it, without the domain's checks again (which took a third of a second for 10,000
    agents; the models' validation of all the agents at once takes about 15 ms)."""
    data = _loads(document)
    return Instance.model_construct(
        name=data.get("name", "instance"),
        grid=Grid.model_validate(data["grid"]),
        horizon=data["horizon"],
        agents=_AGENTS.validate_python(data["agents"]),
        horizon_soft=data.get("horizon_soft", False),
    )
