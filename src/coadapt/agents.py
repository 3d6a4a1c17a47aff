"""Agent ids, figure labels and colours: plain Python, so the report layer needs no JAX.

``agent_k`` is the k-th robot of a layout; the paper names the robots by colour (Fig. 1a).
"""

from __future__ import annotations

from coadapt.errors import UserError

#: Figure labels and colours of the paper's agents (Fig. 1a, Figs. 2-3).
AGENT_LABELS = ("blue", "red", "orange", "green", "purple", "brown", "pink", "gray")
AGENT_COLORS = (
    "#0a2cf5",
    "#f0485a",
    "#ff7f0e",
    "#98e6a4",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
)


def agent_ids(n_agents: int) -> list[str]:
    return [f"agent_{k}" for k in range(n_agents)]


def agent_label(k: int) -> str:
    return AGENT_LABELS[k] if k < len(AGENT_LABELS) else f"agent_{k}"


def agent_color(k: int) -> str:
    return AGENT_COLORS[k % len(AGENT_COLORS)]


def _digits(text: str) -> bool:
    return text.isascii() and text.isdigit()


def agent_index(agent: str | int, n_agents: int) -> int:
    """``agent_k`` (or ``k``) to ``k``, with a clear error for a wrong id."""
    if isinstance(agent, bool):  # an int to Python, but never an agent id
        raise UserError(f"unknown agent id {agent!r}; use agent_0 .. agent_{n_agents - 1}")
    # ASCII digits only: str.isdigit() also takes '²', which int() refuses.
    if isinstance(agent, int) or (isinstance(agent, str) and _digits(agent)):
        k = int(agent)
    elif isinstance(agent, str) and agent.startswith("agent_") and _digits(agent[6:]):
        k = int(agent[6:])
    else:
        raise UserError(f"unknown agent id {agent!r}; use agent_0 .. agent_{n_agents - 1}")
    if not 0 <= k < n_agents:
        raise UserError(f"unknown agent id {agent!r}; use agent_0 .. agent_{n_agents - 1}")
    return k
