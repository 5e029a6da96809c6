"""Structured coordination constraints and their natural-language text (paper section 4.4).

The built-in planner reads the structured fields; an LLM reads ``text``. Kinds:

- ``avoid``: the agent must not be at ``cell`` at timestep ``t`` (``other`` will be there).
- ``synchronize``: finish the current phase before the boundary timestep ``t``.
- ``stagger``: the agent shares a coordination role with ``other``; it must not enter any cell of
  ``region`` before timestep ``t`` (a delay of ``delay`` steps against its previous plan).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict


class Constraint(BaseModel):
    model_config = ConfigDict(frozen=True)

    kind: Literal["avoid", "synchronize", "stagger"]
    agent: str
    t: int
    cell: tuple[int, int] | None = None
    other: str | None = None
    region: tuple[tuple[int, int], ...] = ()
    delay: int = 0
    iteration: int = 1

    @property
    def text(self) -> str:
        return render(self)


def render(c: Constraint) -> str:
    """The paper's text templates, filled in."""
    if c.kind == "avoid":
        x, y = c.cell
        return (f"AVOID position ({x},{y}) at timestep {c.t}. Robot {c.other} will be there. "
                "Take an alternate route or wait one step.")
    if c.kind == "synchronize":
        return (f"SYNCHRONIZE at phase boundary t={c.t}. Complete your current phase actions before "
                f"timestep {c.t} to avoid the critical coordination window.")
    cells = ", ".join(f"({x},{y})" for x, y in c.region)
    return (f"You share a coordination role with Robot {c.other}. Stagger your movements through the shared "
            f"region, one of you should delay by 1-2 timesteps: do not enter {cells} before timestep {c.t}.")
