"""Relational networks: who cares about whose outcome (paper, section "Proposed Method").

A relational network is a directed weighted graph ``G = (V, E, W)`` over the ``n`` agents.
``w_ij`` in ``[0, 1]`` is how much agent ``i`` cares about agent ``j``'s outcome; an edge
``i -> j`` exists when ``w_ij > 0``. The team reward of eq. (2) is

    r_team = sum_i sum_{j in E_i} w_ij r_j = sum_j c_j r_j,   c_j = sum_i w_ij,

so the network acts on learning only through the column sums ``c_j`` (:meth:`coefficients`)
for VDN/QMIX, and through the rows (:func:`relational_rewards`) for independent learners.

:class:`RelationalNetwork` is the host-side, validated, immutable description (configs, CLI,
plots). :func:`team_reward`, :func:`relational_rewards` and :func:`support_matrix` are the
jit/vmap-safe pieces the trainer calls on plain ``(n, n)`` arrays.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.env.core import agent_color, agent_index
from coadapt.errors import UserError
from coadapt.numerics import fixed_order_sum

if TYPE_CHECKING:
    import networkx as nx
    from matplotlib.axes import Axes

__all__ = [
    "RelationalNetwork",
    "parse_relations",
    "relational_rewards",
    "support_matrix",
    "team_reward",
]

AgentId = int | str


def _name(k: int) -> str:
    return f"agent_{k}"


def _validated(matrix: Any) -> np.ndarray:
    """A read-only float32 copy of ``matrix``, or a CoadaptError naming the bad edge."""
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UserError(
            f"relational network: weights must be an (n, n) matrix of numbers ({exc})"
        ) from None
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] < 1:
        raise UserError(
            f"relational network: weights must be a square (n, n) matrix with n >= 1, "
            f"got shape {m.shape}"
        )
    bad = np.argwhere(~np.isfinite(m) | (m < 0.0) | (m > 1.0))
    if len(bad):
        i, j = bad[0]
        raise UserError(
            f"relational network: edge {_name(int(i))} -> {_name(int(j))} has weight "
            f"{m[i, j]:g}; weights must lie in [0, 1]"
        )
    if not (m > 0.0).any():
        raise UserError(
            "relational network: every weight is 0, so the team reward would be 0; "
            "give at least one edge a positive weight (e.g. the self-loops of 'self')"
        )
    out = m.astype(np.float32)
    out.flags.writeable = False
    return out


def _weight(value: Any, where: str) -> float:
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise UserError(
            f"relational network: {where} has weight {value!r}; use a number in [0, 1]"
        ) from None
    if not (math.isfinite(w) and 0.0 <= w <= 1.0):
        raise UserError(f"relational network: {where} has weight {w:g}; weights must lie in [0, 1]")
    return w


def _agent_list(agents: AgentId | Iterable[AgentId], n: int) -> list[int]:
    items: Iterable[AgentId] = [agents] if isinstance(agents, (int, str)) else agents
    return sorted({agent_index(a, n) for a in items})


@dataclass(frozen=True, eq=False)
class RelationalNetwork:
    """A validated relational network; ``weights[i, j] = w_ij`` (read-only float32 ``(n, n)``).

    Equality compares the weights; instances are hashable and safe to share.
    """

    weights: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "weights", _validated(self.weights))

    # -- constructors -------------------------------------------------------------------------

    @classmethod
    def from_matrix(cls, matrix: Any) -> RelationalNetwork:
        """From any ``(n, n)`` array-like of weights in ``[0, 1]``."""
        return cls(np.asarray(matrix))

    @classmethod
    def from_edges(cls, n: int, edges: Iterable[Any]) -> RelationalNetwork:
        """From the config form: ``[i, j, w]`` / ``[i, j]`` (w = 1) or
        ``{"from": "agent_0", "to": "agent_3", "weight": 1.0}`` (weight defaults to 1).

        Agents are ints or ``"agent_k"``. Only the listed edges exist: self-loops are not
        implied, so list ``[k, k, 1]`` to keep agent ``k``'s own reward. A repeated edge is an
        error.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise UserError(f"relational network: n must be an integer >= 1, got {n!r}")
        m = np.zeros((n, n), np.float64)
        seen: set[tuple[int, int]] = set()
        for edge in edges:
            if isinstance(edge, Mapping):
                unknown = set(edge) - {"from", "to", "weight"}
                if unknown or "from" not in edge or "to" not in edge:
                    raise UserError(
                        f"relational network: bad edge {dict(edge)!r}; use "
                        '{"from": "agent_i", "to": "agent_j", "weight": w}'
                    )
                src, dst, raw = edge["from"], edge["to"], edge.get("weight", 1.0)
            elif isinstance(edge, Sequence) and not isinstance(edge, str) and len(edge) in (2, 3):
                src, dst = edge[0], edge[1]
                raw = edge[2] if len(edge) == 3 else 1.0
            else:
                raise UserError(
                    f"relational network: bad edge {edge!r}; use [i, j, w] or "
                    '{"from": "agent_i", "to": "agent_j", "weight": w}'
                )
            i, j = agent_index(src, n), agent_index(dst, n)
            where = f"edge {_name(i)} -> {_name(j)}"
            if (i, j) in seen:
                raise UserError(f"relational network: {where} is listed twice; keep one")
            seen.add((i, j))
            m[i, j] = _weight(raw, where)
        return cls(m)

    @classmethod
    def from_networkx(cls, graph: nx.Graph) -> RelationalNetwork:
        """From a networkx graph with nodes ``0..n-1`` or ``"agent_k"`` and edge attribute
        ``weight`` (default 1). An undirected graph means both directions for each edge."""
        if graph.is_multigraph():
            raise UserError("relational network: multigraphs are not supported; use nx.DiGraph")
        nodes = list(graph.nodes)
        n = len(nodes)
        if n < 1:
            raise UserError("relational network: the graph has no nodes; add one per agent")
        index = {node: agent_index(node, n) for node in nodes}
        if len(set(index.values())) != n:
            raise UserError(
                f"relational network: graph nodes {nodes!r} name some agent twice; "
                f"use 0..{n - 1} or agent_0..agent_{n - 1} once each"
            )
        m = np.zeros((n, n), np.float64)
        for u, v, data in graph.edges(data=True):
            i, j = index[u], index[v]
            w = _weight(data.get("weight", 1.0), f"edge {_name(i)} -> {_name(j)}")
            m[i, j] = w
            if not graph.is_directed():
                m[j, i] = w
        return cls(m)

    # -- presets (Fig. 1b, 1c) ------------------------------------------------------------------

    @classmethod
    def self_interested(cls, n: int) -> RelationalNetwork:
        """Fig. 1b: only self-loops of weight 1, i.e. VDN's equally weighted team reward."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise UserError(f"relational network: n must be an integer >= 1, got {n!r}")
        return cls(np.eye(n))

    @classmethod
    def support(
        cls, n: int, agents: AgentId | Iterable[AgentId], weight: float = 1.0
    ) -> RelationalNetwork:
        """Fig. 1c: every agent keeps its self-loop and every *other* agent gains an edge of
        ``weight`` to each supported agent. No supported agents gives :meth:`self_interested`."""
        base = cls.self_interested(n).weights.astype(np.float64)
        w = _weight(weight, "a support edge")
        for j in _agent_list(agents, n):
            others = np.arange(n) != j
            base[others, j] = w
        return cls(base)

    # -- views ---------------------------------------------------------------------------------

    @property
    def n_agents(self) -> int:
        return int(self.weights.shape[0])

    def edges(self) -> list[tuple[int, int, float]]:
        """``(i, j, w_ij)`` for every edge with ``w_ij > 0``, row by row."""
        return [
            (int(i), int(j), float(self.weights[i, j]))
            for i, j in zip(*np.nonzero(self.weights > 0.0), strict=True)
        ]

    def to_config(self) -> list[dict[str, Any]]:
        """The dict edge form accepted by :meth:`from_edges` (for TOML/JSON configs)."""
        return [{"from": _name(i), "to": _name(j), "weight": w} for i, j, w in self.edges()]

    def to_networkx(self) -> nx.DiGraph:
        """A ``DiGraph`` with nodes ``0..n-1`` (attribute ``name="agent_k"``) and weighted
        edges for ``w_ij > 0``."""
        import networkx as nx  # here: training never draws, so a worker never loads networkx

        graph = nx.DiGraph()
        graph.add_nodes_from((k, {"name": _name(k)}) for k in range(self.n_agents))
        graph.add_weighted_edges_from(self.edges())
        return graph

    def coefficients(self) -> np.ndarray:
        """Column sums ``c_j = sum_i w_ij``: the weight of ``r_j`` in ``r_team`` (eq. 2)."""
        out = self.weights.sum(axis=0, dtype=np.float32)
        out.flags.writeable = False
        return out

    def supported(self) -> list[int]:
        """Agents ``j`` that some other agent cares about (``w_ij > 0`` for an ``i != j``)."""
        off = self.weights * (1.0 - np.eye(self.n_agents, dtype=np.float32))
        return [int(j) for j in np.nonzero(off.max(axis=0) > 0.0)[0]]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RelationalNetwork):
            return NotImplemented
        return bool(np.array_equal(self.weights, other.weights))

    def __hash__(self) -> int:
        return hash((self.weights.shape, self.weights.tobytes()))

    def __repr__(self) -> str:
        return f"RelationalNetwork(n_agents={self.n_agents}, edges={self.edges()!r})"

    # -- drawing (the inset of the published results figure) -----------------------------------

    def positions(self) -> np.ndarray:
        """Node centres for :meth:`draw`: the 2x2 grid of Fig. 1 for four agents (blue
        top-left, red top-right, orange bottom-left, green bottom-right), else a circle."""
        n = self.n_agents
        if n == 4:
            return np.array([[0.0, 1.0], [1.0, 1.0], [0.0, 0.0], [1.0, 0.0]])
        if n == 1:
            return np.zeros((1, 2))
        # Start at the top and go clockwise, like reading the 2x2 grid.
        angle = np.pi / 2 - 2 * np.pi * np.arange(n) / n
        radius = 0.5 / np.sin(np.pi / n) if n > 2 else 0.5
        return radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)

    def draw(
        self,
        ax: Axes,
        labels: Sequence[str] | None = None,
        colors: Sequence[str] | None = None,
    ) -> Axes:
        """Draw the network on ``ax``: filled circles in the agents' paper colours, arrows for
        edges, small loops for self-loops, weight labels where ``w != 1``; the axis is turned
        off. ``labels`` are optional texts inside the nodes. Returns ``ax``.

        Every edge (self-loops included) is one ``FancyArrowPatch`` and every agent one
        ``Circle`` in ``ax.patches``.
        """
        # Here: training never draws, so a worker never loads matplotlib.
        from matplotlib.patches import Circle, FancyArrowPatch
        from matplotlib.path import Path

        n = self.n_agents
        if labels is not None and len(labels) != n:
            raise UserError(f"draw: got {len(labels)} labels for {n} agents; give one each")
        if colors is not None and len(colors) != n:
            raise UserError(f"draw: got {len(colors)} colours for {n} agents; give one each")
        pos = self.positions()
        node_r = 0.17
        centre = pos.mean(axis=0)
        arrow_kw: dict[str, Any] = {
            "arrowstyle": "-|>",
            "mutation_scale": 10,
            "color": "black",
            "linewidth": 0.9,
            "zorder": 1,
            "shrinkA": 0.0,
            "shrinkB": 0.0,
        }

        def weight_text(x: float, y: float, w: float) -> None:
            if not math.isclose(w, 1.0):
                box = {"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8}
                ax.text(x, y, f"{w:g}", fontsize=8, ha="center", va="center", zorder=3, bbox=box)

        for i, j, w in self.edges():
            if i == j:
                # A loop on the node's outer side: vertical for the 2x2 grid as in the
                # figure's inset, radial otherwise.
                out = pos[i] - centre
                if n == 4:
                    out = np.array([0.0, 1.0 if pos[i, 1] > centre[1] else -1.0])
                norm = float(np.linalg.norm(out))
                out = out / norm if norm > 1e-9 else np.array([0.0, 1.0])
                side = np.array([-out[1], out[0]])
                a, b = np.cos(0.6), np.sin(0.6)
                start = pos[i] + node_r * (a * out + b * side)
                end = pos[i] + node_r * (a * out - b * side)
                c1 = pos[i] + 2.6 * node_r * out + 1.3 * node_r * side
                c2 = pos[i] + 2.6 * node_r * out - 1.3 * node_r * side
                path = Path([start, c1, c2, end], [Path.MOVETO] + [Path.CURVE4] * 3)
                ax.add_patch(FancyArrowPatch(path=path, **arrow_kw))
                tip = pos[i] + 2.25 * node_r * out
                weight_text(float(tip[0]), float(tip[1]), w)
                continue
            d = pos[j] - pos[i]
            unit = d / float(np.linalg.norm(d))
            # Bend both arrows of a two-way pair so they do not overlap.
            rad = 0.2 if self.weights[j, i] > 0.0 else 0.0
            start, end = pos[i] + node_r * unit, pos[j] - node_r * unit
            arrow = FancyArrowPatch(
                tuple(start), tuple(end), connectionstyle=f"arc3,rad={rad}", **arrow_kw
            )
            ax.add_patch(arrow)
            # arc3's control point lies rad * length to the right of the midpoint; the label
            # sits 65% of the way along, so labels of crossing or two-way edges stay apart.
            control = (start + end) / 2 + rad * float(np.linalg.norm(end - start)) * np.array(
                [unit[1], -unit[0]]
            )
            t = 0.65
            mid = (1 - t) ** 2 * start + 2 * t * (1 - t) * control + t**2 * end
            weight_text(float(mid[0]), float(mid[1]), w)
        for k in range(n):
            color = colors[k] if colors is not None else agent_color(k)
            ax.add_patch(Circle(tuple(pos[k]), node_r, facecolor=color, edgecolor="none", zorder=2))
            if labels is not None:
                ax.text(
                    float(pos[k, 0]),
                    float(pos[k, 1]),
                    labels[k],
                    ha="center",
                    va="center",
                    fontsize=8,
                    zorder=3,
                )
        pad = node_r * 3.2
        ax.set_xlim(pos[:, 0].min() - pad, pos[:, 0].max() + pad)
        ax.set_ylim(pos[:, 1].min() - pad, pos[:, 1].max() + pad)
        ax.set_aspect("equal")
        ax.axis("off")
        return ax


def parse_relations(spec: str, n: int) -> RelationalNetwork:
    """A network from a CLI string: ``self`` (Fig. 1b), ``support:agent_3`` (Fig. 1c),
    ``support:agent_1,agent_3`` (several supported agents) or ``support:agent_3@0.5`` (support
    edges of weight 0.5; a trailing ``@w`` applies to every listed agent)."""
    text = spec.strip().lower()
    usage = "use self, support:agent_k, support:agent_i,agent_k or support:agent_k@<w>"
    if text in ("self", "self-interested", "self_interested"):
        return RelationalNetwork.self_interested(n)
    if not text.startswith("support:"):
        raise UserError(f"unknown relational network {spec!r}; {usage}")
    body = text.split(":", 1)[1]
    weight: float = 1.0
    if "@" in body:
        body, raw = body.rsplit("@", 1)
        weight = _weight(raw.strip(), f"{spec!r}: a support edge")
    names = [part.strip() for part in body.split(",")]
    if not body.strip() or any(not part for part in names):
        raise UserError(f"relational network {spec!r} names no agent; {usage}")
    return RelationalNetwork.support(n, names, weight)


# -- jit/vmap-safe functions for the trainer --------------------------------------------------


def _weights_array(weights: jax.Array | np.ndarray | RelationalNetwork) -> jax.Array:
    if isinstance(weights, RelationalNetwork):
        return jnp.asarray(weights.weights)
    return jnp.asarray(weights)


def relational_rewards(
    weights: jax.Array | np.ndarray | RelationalNetwork, rewards: jax.Array
) -> jax.Array:
    """Per-agent relational reward ``sum_j w_ij r_j``: ``(n, n), (..., n) -> (..., n)``.

    Row ``i`` of eq. (2): what an independent learner ``i`` maximises.
    """
    w = _weights_array(weights)
    r = jnp.asarray(rewards)
    dtype = jnp.result_type(w.dtype, r.dtype, jnp.float32)
    return jnp.einsum("ij,...j->...i", w.astype(dtype), r.astype(dtype))


def team_reward(
    weights: jax.Array | np.ndarray | RelationalNetwork, rewards: jax.Array
) -> jax.Array:
    """Eq. (2), ``r_team = sum_i sum_{j in E_i} w_ij r_j``: ``(n, n), (..., n) -> (...)``."""
    w = _weights_array(weights)
    r = jnp.asarray(rewards)
    dtype = jnp.result_type(w.dtype, r.dtype, jnp.float32)
    # sum_i w_ij is the coefficient of r_j; contracting it first is one dot per sample.
    coefficients = fixed_order_sum(w.astype(dtype), axis=0)
    return jnp.einsum("j,...j->...", coefficients, r.astype(dtype))


def support_matrix(mask: jax.Array, weight: jax.Array | float = 1.0) -> jax.Array:
    """Traceable Fig. 1c matrix for a boolean ``(n,)`` mask of supported agents.

    Equals ``RelationalNetwork.support(n, agents, weight).weights`` when ``mask`` names
    ``agents`` and the identity when ``mask`` is all False. ``weight`` may be traced.
    """
    mask = jnp.asarray(mask, bool)
    n = mask.shape[-1]
    eye = jnp.eye(n, dtype=jnp.float32)
    w = jnp.asarray(weight, jnp.float32)
    # Column j off the diagonal is `weight` when j is supported; the diagonal stays 1.
    return eye + (1.0 - eye) * jnp.where(mask, w, 0.0)[..., None, :]
