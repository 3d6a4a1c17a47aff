"""Malfunctions, in one place: the grammar, the per-agent device form, and the schedule.

A malfunction overrides an agent's chosen action (paper, "Experiments": the green robot
"cannot move" from episode 5,000): ``immobile``, ``one-way:<dir>`` or ``erratic:<p>``. As
data (:class:`Malfunctions`, one entry per agent) it never recompiles the environment; a
:class:`Schedule` says which agent breaks at which episode, for the trainer, and is never shown
to the learners. The host-side reading of a run's schedule (what is in force at an episode,
its description) is ``coadapt.experiment.schedule``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from coadapt.agents import agent_index
from coadapt.env import rules
from coadapt.errors import CoadaptError

DIRECTION_NAMES = {"up": rules.UP, "down": rules.DOWN, "left": rules.LEFT, "right": rules.RIGHT}


@struct.dataclass
class Malfunctions:
    """Per-agent malfunction assignment, as data (changing it never recompiles)."""

    kind: jax.Array  # (n,) int32: rules.HEALTHY / IMMOBILE / ONE_WAY / ERRATIC
    direction: jax.Array  # (n,) int32: the one allowed move for ONE_WAY
    prob: jax.Array  # (n,) float32: the replacement probability for ERRATIC

    @staticmethod
    def healthy(n_agents: int) -> Malfunctions:
        return Malfunctions(
            kind=jnp.zeros(n_agents, jnp.int32),
            direction=jnp.zeros(n_agents, jnp.int32),
            prob=jnp.zeros(n_agents, jnp.float32),
        )


def parse_malfunction(spec: str) -> tuple[int, int, float]:
    """``none``, ``immobile``, ``one-way:<up|down|left|right>`` or ``erratic:<p>``."""
    text = spec.strip().lower()
    if text in ("none", "healthy", ""):
        return rules.HEALTHY, 0, 0.0
    if text == "immobile":
        return rules.IMMOBILE, 0, 0.0
    if text.startswith("one-way:"):
        direction = text.split(":", 1)[1]
        if direction not in DIRECTION_NAMES:
            raise CoadaptError(
                f"malfunction {spec!r}: unknown direction {direction!r}; use up, down, left or right"
            )
        return rules.ONE_WAY, DIRECTION_NAMES[direction], 0.0
    if text.startswith("erratic:"):
        raw = text.split(":", 1)[1]
        try:
            p = float(raw)
        except ValueError:
            p = -1.0
        if not 0.0 <= p <= 1.0:
            raise CoadaptError(
                f"malfunction {spec!r}: p must be a number in [0, 1], e.g. erratic:0.3"
            )
        return rules.ERRATIC, 0, p
    raise CoadaptError(
        f"unknown malfunction {spec!r}; use immobile, one-way:<up|down|left|right> or erratic:<p>"
    )


def malfunctions_from(spec: Mapping[str, str] | None, n_agents: int) -> Malfunctions:
    """``{"agent_3": "immobile", ...}`` to a :class:`Malfunctions` assignment."""
    kind = np.zeros(n_agents, np.int32)
    direction = np.zeros(n_agents, np.int32)
    prob = np.zeros(n_agents, np.float32)
    for agent, text in (spec or {}).items():
        k = agent_index(agent, n_agents)
        kind[k], direction[k], prob[k] = parse_malfunction(text)
    return Malfunctions(jnp.asarray(kind), jnp.asarray(direction), jnp.asarray(prob))


@struct.dataclass
class Schedule:
    """Scheduled malfunctions (never shown to the learners): entry k hits ``agent[k]`` from
    ``episode[k]`` on with the given kind/direction/probability."""

    agent: jax.Array  # (K,) int32
    episode: jax.Array  # (K,) int32
    kind: jax.Array  # (K,) int32
    direction: jax.Array  # (K,) int32
    prob: jax.Array  # (K,) float32

    def malfunctions_at(self, episode: jax.Array, n_agents: int) -> Malfunctions:
        m = Malfunctions.healthy(n_agents)
        kind, direction, prob = m.kind, m.direction, m.prob
        for k in range(self.agent.shape[0]):  # static: the number of scheduled entries
            hit = (jnp.arange(n_agents) == self.agent[k]) & (episode >= self.episode[k])
            kind = jnp.where(hit, self.kind[k], kind)
            direction = jnp.where(hit, self.direction[k], direction)
            prob = jnp.where(hit, self.prob[k], prob)
        return Malfunctions(kind, direction, prob)

    def fires_at(self, episode: jax.Array, n_agents: int) -> tuple[jax.Array, jax.Array]:
        """For the oracle trigger: (any entry starts now, which agents)."""
        now = self.episode == episode
        agents = (jnp.arange(n_agents)[None, :] == self.agent[:, None]) & now[:, None]
        return now.any(), agents.any(axis=0)


def schedule_from(entries: Sequence[tuple[str | int, str, int]], n_agents: int) -> Schedule:
    """``[(agent, type, episode), ...]`` (the config's ``[[malfunctions]]``) to a Schedule."""
    rows = []
    for agent, kind_text, episode in entries:
        kind, direction, prob = parse_malfunction(kind_text)
        rows.append((agent_index(agent, n_agents), episode, kind, direction, prob))
    arr = np.array(rows, dtype=np.float64).reshape(-1, 5)
    return Schedule(
        agent=jnp.asarray(arr[:, 0], jnp.int32),
        episode=jnp.asarray(arr[:, 1], jnp.int32),
        kind=jnp.asarray(arr[:, 2], jnp.int32),
        direction=jnp.asarray(arr[:, 3], jnp.int32),
        prob=jnp.asarray(arr[:, 4], jnp.float32),
    )
