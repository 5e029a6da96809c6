"""Plans as text: the compact run-length form of an agent's actions, and lacam3's ``result.txt`` solution.

Run-length form (docs/plans.md): an agent's actions as runs ``<count><letter>``, one letter per action:
``N`` move-N, ``S`` move-S, ``E`` move-E, ``W`` move-W, ``P`` pick-up, ``D`` put-down, ``H`` wait (hold).
``["move-E", "move-E", "move-E", "move-N", "wait", "wait"]`` is ``"3E1N2H"``; an empty plan is ``""``. The
writer always gives the count; the reader takes a run without a count as one action (``"3EN2H"``).

This module loads no numpy (the Python client reads the run-length form with it); the lacam writer simulates
the plans, so it imports the simulator when called.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

from app.core.domain import ACTIONS, DomainError

LETTERS = {"move-N": "N", "move-S": "S", "move-E": "E", "move-W": "W", "pick-up": "P", "put-down": "D", "wait": "H"}
ACTION_OF = {letter: action for action, letter in LETTERS.items()}
assert set(LETTERS) == set(ACTIONS)
COMPACT_PLANS_ABOVE = 100_000  # actions in all (N x T) above which plans are given in this form by default
_RUN = re.compile(r"(\d*)([NSEWPDH])")


def encode_runs(actions: Sequence[str]) -> str:
    """An agent's actions in the run-length form (see the module docstring)."""
    out: list[str] = []
    k = 0
    while k < len(actions):
        end = k
        while end < len(actions) and actions[end] == actions[k]:
            end += 1
        out.append(f"{end - k}{LETTERS[actions[k]]}")
        k = end
    return "".join(out)


def decode_runs(text: str, field: str = "plans") -> list[str]:
    """The actions a run-length string stands for; a DomainError naming ``field`` and the first bad character."""
    actions: list[str] = []
    position = 0
    for match in _RUN.finditer(text):
        if match.start() != position:
            break
        count = int(match.group(1)) if match.group(1) else 1
        if count < 1:
            raise DomainError(field, f"run-length plan: a run of {count} at character {match.start() + 1}")
        actions += [ACTION_OF[match.group(2)]] * count
        position = match.end()
    if position != len(text):
        raise DomainError(
            field,
            f"run-length plan: {text[position : position + 8]!r} at character {position + 1} is not <count><letter> "
            f"with a letter of {''.join(ACTION_OF)}",
        )
    return actions


def encode_plans(plans: Mapping[str, Sequence[str]]) -> dict[str, str]:
    return {aid: encode_runs(actions) for aid, actions in plans.items()}


def decode_plans(plans: Mapping[str, str | Sequence[str]], field: str = "plans") -> dict[str, list[str]]:
    """Plans by agent id, each a run-length string or an action list, as action lists."""
    return {aid: decode_runs(p, f"{field}.{aid}") if isinstance(p, str) else list(p) for aid, p in plans.items()}
