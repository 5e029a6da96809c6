"""The stored form of an iteration's constraints: no text (it is rendered from the other fields), no reserved
path where the iteration's own plan gives it, and the constraints in force next written out only when this
iteration made them.

Each list is stored as entries read against a list of constraints before it (``previous``) and against the
iteration's joint plan. ``constraints`` (given in the iteration) are read against nothing, ``next_constraints``
against ``constraints``:

- ``i`` (an int): ``previous[i]``; a reservation shows the reserved agent's cells over its window in this
  iteration's plan (the loop refreshes every reservation from the current plans, so this is the usual case);
- ``[i, path]``: ``previous[i]`` with that reserved path, when it is not the one the plan gives;
- an object: a constraint written out, without its ``text`` and without the fields at their defaults; a
  reservation gives its last timestep as ``until`` and leaves out its ``path`` when the plan gives that path.

A list of whole constraint objects (the form stored before) reads the same, so old rows read unchanged.
"""

from __future__ import annotations

from typing import Any

from app.core.models import Constraint, IterationRecord

_DEFAULTS: dict[str, Any] = {"cell": None, "region": [], "delay": 0}


def encode_constraints(
    constraints: list[Constraint], previous: list[Constraint], positions: list, agent_ids: list[str]
) -> list[Any]:
    """``constraints`` as entries against ``previous`` and the plan's ``positions`` (N x (T+1) x 2, rows in
    ``agent_ids`` order); :func:`decode_constraints` gives them back equal."""
    route = _route_reader(positions, agent_ids)
    index = {_identity(c): i for i, c in enumerate(previous)}
    out: list[Any] = []
    for c in constraints:
        i = index.get(_identity(c))
        from_plan = c.kind != "reserve" or c.path == route(c.other, c.t, c.until)
        if i is not None:
            out.append(i if from_plan else [i, [list(cell) for cell in c.path]])
        else:
            out.append(_written_out(c, from_plan))
    return out


def decode_constraints(
    entries: list[Any], previous: list[Constraint], positions: list, agent_ids: list[str]
) -> list[Constraint]:
    """The constraints that ``entries`` (from :func:`encode_constraints`, or whole constraint objects) stand for."""
    route = _route_reader(positions, agent_ids)
    out = []
    for entry in entries:
        if isinstance(entry, dict):
            fields = {**_DEFAULTS, **entry}
            if fields["kind"] == "reserve" and "path" not in fields:
                fields["path"] = route(fields["other"], fields["t"], fields["until"])
            out.append(Constraint.model_validate({k: v for k, v in fields.items() if k not in ("until", "text")}))
            continue
        i, path = (entry, None) if isinstance(entry, int) else entry
        c = previous[i]
        if c.kind == "reserve":
            c = c.model_copy(
                update={"path": route(c.other, c.t, c.until) if path is None else tuple(tuple(cell) for cell in path)}
            )
        out.append(c)
    return out


def stored_iteration(record: IterationRecord) -> dict[str, Any]:
    """The JSON an iteration is stored as: its analysis without the CP factors, the factors (``cp``), and its
    constraint lists in the compact form."""
    analysis = record.analysis.model_dump(mode="json")
    cp, analysis["cp"] = analysis["cp"], None
    positions, ids = analysis["positions"] or [], analysis["agent_ids"]
    return {
        "analysis": analysis,
        "cp": cp,
        "constraints": encode_constraints(record.constraints, [], positions, ids),
        "next_constraints": encode_constraints(record.next_constraints, record.constraints, positions, ids),
    }


def stored_constraints(
    analysis: dict[str, Any], constraints: list[Any], next_constraints: list[Any]
) -> tuple[list[Constraint], list[Constraint]]:
    """An iteration's (given, in force next) constraints from their stored form and its stored analysis."""
    positions, ids = analysis.get("positions") or [], analysis["agent_ids"]
    given = decode_constraints(constraints, [], positions, ids)
    return given, decode_constraints(next_constraints, given, positions, ids)


def new_constraint_count(entries: list[Any], iteration: int) -> int:
    """How many of an iteration's stored ``next_constraints`` entries that iteration made."""
    return sum(1 for e in entries if isinstance(e, dict) and e.get("iteration", 1) == iteration)


def _identity(c: Constraint) -> tuple:
    """Everything of a constraint but its reserved cells, which the loop refreshes from the current plans."""
    return (c.kind, c.agent, c.t, c.cell, c.other, c.region, c.delay, c.iteration, len(c.path))


def _written_out(c: Constraint, path_from_plan: bool) -> dict[str, Any]:
    fields = c.model_dump(mode="json", exclude={"text", "path"})
    fields = {k: v for k, v in fields.items() if k not in _DEFAULTS or v != _DEFAULTS[k]}
    if c.kind == "reserve":
        fields["until"] = c.until
        if not path_from_plan:
            fields["path"] = [list(cell) for cell in c.path]
    return fields


def _route_reader(positions: list, agent_ids: list[str]):
    """``route(aid, first, last)``: the agent's cells at timesteps first..last, as the loop's reservations hold them."""
    rows = {aid: k for k, aid in enumerate(agent_ids)}
    read: dict[str, list[tuple[int, int]]] = {}

    def route(aid: str, first: int, last: int) -> tuple[tuple[int, int], ...]:
        if aid not in rows or not positions:
            return ()
        if aid not in read:
            read[aid] = [tuple(cell) for cell in positions[rows[aid]]]
        return tuple(read[aid][first : last + 1])

    return route
