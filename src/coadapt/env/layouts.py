"""Grid layouts: text parsing, validation and the shipped presets.

A text layout has one line per row, all of the same length. ``.`` is an empty cell,
``*`` a resource, and a digit ``k`` the start cell of ``agent_k``.
"""

from __future__ import annotations

from dataclasses import dataclass

from coadapt.errors import UserError

Cell = tuple[int, int]

#: The paper's 4x4 world (section "Environment", Fig. 1a): agents in the central 2x2 block in
#: the colour order of the relational-network drawing, resources in the corners.
PAPER = "*..*\n.01.\n.23.\n*..*"

PRESETS: dict[str, str] = {
    "paper": PAPER,
    # Larger worlds for the studies beyond the paper (docs/sweeps.md).
    "wide6": "*....*\n......\n.0123.\n......\n*....*",
    "big6x6": "*....*\n.0..1.\n......\n......\n.2..3.\n*....*",
    "six-agents": "*.*.*.*\n.......\n.01234.\n...5...\n*.....*",
}

#: Default episode limits per preset; the paper's world uses 25 steps.
PRESET_MAX_STEPS: dict[str, int] = {"paper": 25, "wide6": 30, "big6x6": 40, "six-agents": 40}


@dataclass(frozen=True)
class Layout:
    """A validated grid: its size, the agents' start cells (index = agent id) and the resources."""

    height: int
    width: int
    agent_starts: tuple[Cell, ...]
    resources: tuple[Cell, ...]
    name: str = "custom"

    @property
    def n_agents(self) -> int:
        return len(self.agent_starts)

    @property
    def n_resources(self) -> int:
        return len(self.resources)

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise UserError(f"layout {self.name!r}: the grid must be at least 1x1")
        if not self.agent_starts:
            raise UserError(f"layout {self.name!r}: it has no agents; add a digit 0..9")
        if not self.resources:
            raise UserError(f"layout {self.name!r}: it has no resources; add at least one '*'")
        for kind, cells in (("agent", self.agent_starts), ("resource", self.resources)):
            for r, c in cells:
                if not (0 <= r < self.height and 0 <= c < self.width):
                    raise UserError(
                        f"layout {self.name!r}: {kind} cell ({r}, {c}) lies outside the "
                        f"{self.height}x{self.width} grid"
                    )
        if len(set(self.agent_starts)) != len(self.agent_starts):
            raise UserError(f"layout {self.name!r}: two agents start on the same cell")
        if len(set(self.resources)) != len(self.resources):
            raise UserError(f"layout {self.name!r}: two resources share a cell")

    def to_text(self) -> str:
        """The text form; an agent standing on a resource is shown by its digit."""
        grid = [["." for _ in range(self.width)] for _ in range(self.height)]
        for r, c in self.resources:
            grid[r][c] = "*"
        for k, (r, c) in enumerate(self.agent_starts):
            grid[r][c] = str(k)
        return "\n".join("".join(row) for row in grid)


def parse_layout(text: str, name: str = "custom") -> Layout:
    """Parse a text layout; errors name the row, the column and the problem."""
    rows = [line.rstrip("\r") for line in text.strip("\n").split("\n")]
    rows = [row.strip() for row in rows]
    if not rows or not rows[0]:
        raise UserError(f"layout {name!r}: it is empty; give rows of '.', '*' and agent digits")
    width = len(rows[0])
    agents: dict[int, Cell] = {}
    resources: list[Cell] = []
    for r, row in enumerate(rows):
        if len(row) != width:
            raise UserError(
                f"layout {name!r}: row {r} has {len(row)} cells but row 0 has {width}; "
                "all rows must have the same length"
            )
        for c, ch in enumerate(row):
            if ch == ".":
                continue
            if ch == "*":
                resources.append((r, c))
            elif ch in "0123456789":  # str.isdigit() would also accept '²' or '٣'
                k = int(ch)
                if k in agents:
                    raise UserError(
                        f"layout {name!r}: row {r}, column {c}: agent digit {k} appears twice"
                    )
                agents[k] = (r, c)
            else:
                raise UserError(
                    f"layout {name!r}: row {r}, column {c}: unknown cell {ch!r}; "
                    "use '.', '*' or an agent digit"
                )
    if not agents:
        raise UserError(f"layout {name!r}: it has no agents; add digits 0, 1, ...")
    missing = [k for k in range(max(agents) + 1) if k not in agents]
    if missing:
        raise UserError(
            f"layout {name!r}: agent digit {missing[0]} is missing; number agents 0..{len(agents) - 1}"
        )
    if not resources:
        raise UserError(f"layout {name!r}: it has no resources; add at least one '*'")
    starts = tuple(agents[k] for k in range(len(agents)))
    return Layout(len(rows), width, starts, tuple(resources), name=name)


def get_layout(spec: str | Layout) -> Layout:
    """A preset name or a text layout (anything containing a newline or a '*')."""
    if isinstance(spec, Layout):
        return spec
    if not isinstance(spec, str):
        raise UserError(
            f"layout {spec!r} is not text; use a preset ({', '.join(sorted(PRESETS))}) or a "
            "text layout (rows separated by newlines)"
        )
    if spec in PRESETS:
        return parse_layout(PRESETS[spec], name=spec)
    if "\n" in spec or "*" in spec or all(ch in ".0123456789" for ch in spec):
        return parse_layout(spec)
    raise UserError(
        f"unknown layout {spec!r}; use a preset ({', '.join(sorted(PRESETS))}) or a text layout"
    )


def default_max_steps(spec: str | Layout) -> int:
    """The preset's episode limit, else 25 (the paper's)."""
    name = spec.name if isinstance(spec, Layout) else spec
    return PRESET_MAX_STEPS.get(name, 25)
