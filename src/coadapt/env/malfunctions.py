"""Malfunctions, in one place: the grammar, the per-agent device form, the schedule, and the
schedule's host-side twin.

A malfunction overrides an agent's chosen action (paper, "Experiments": the green robot
"cannot move" from episode 5,000): ``immobile``, ``one-way:<dir>``, ``erratic:<p>``, or a kind
added with :func:`coadapt.env.rules.register_malfunction` (the kinds are declared there, once;
the grammar here reads them). As data (:class:`Malfunctions`, one entry per agent) it never
recompiles the environment; a :class:`Schedule` says which agent breaks at which episode, for
the trainer, and is never shown to the learners. :class:`HostSchedule` reads the same entries
on the host: what is in force at an episode, the first malfunction during training, its
description, whether it is random.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from coadapt.agents import agent_index, agent_label
from coadapt.env import rules
from coadapt.errors import UserError

DIRECTION_NAMES = {"up": rules.UP, "down": rules.DOWN, "left": rules.LEFT, "right": rules.RIGHT}
#: Malfunction types that mean "healthy" (a schedule entry that breaks nothing).
HEALTHY_TYPES = ("none", *rules.HEALTHY_ALIASES)


@struct.dataclass
class Malfunctions:
    """Per-agent malfunction assignment, as data (changing it never recompiles)."""

    kind: jax.Array  # (n,) int32: a code of rules.MALFUNCTION_KINDS (0: healthy)
    direction: jax.Array  # (n,) int32: a "direction" kind's argument (one-way's one move)
    prob: jax.Array  # (n,) float32: a "probability" kind's argument (erratic's p)

    @staticmethod
    def healthy(n_agents: int) -> Malfunctions:
        return Malfunctions(
            kind=jnp.zeros(n_agents, jnp.int32),
            direction=jnp.zeros(n_agents, jnp.int32),
            prob=jnp.zeros(n_agents, jnp.float32),
        )


def _forms(healthy: bool = False) -> str:
    """``immobile, one-way:<up|down|left|right> or erratic:<p>``: every kind, as written."""
    forms = (["none"] if healthy else []) + [k.form for k in rules.MALFUNCTION_KINDS[1:]]
    return ", ".join(forms[:-1]) + " or " + forms[-1] if len(forms) > 1 else forms[0]


def _argument(spec: str, kind: rules.MalfunctionKind, raw: str) -> tuple[int, float]:
    """The ``(direction, prob)`` of ``kind:raw``."""
    if kind.argument == "direction":
        if raw not in DIRECTION_NAMES:
            raise UserError(
                f"malfunction {spec!r}: unknown direction {raw!r}; use up, down, left or right"
            )
        return DIRECTION_NAMES[raw], 0.0
    try:
        p = float(raw)
    except ValueError:
        p = -1.0
    if not 0.0 <= p <= 1.0:
        raise UserError(f"malfunction {spec!r}: p must be a number in [0, 1], e.g. {kind.name}:0.3")
    return 0, p


def parse_malfunction(spec: str) -> tuple[int, int, float]:
    """``none``, ``immobile``, ``one-way:<up|down|left|right>``, ``erratic:<p>`` or a
    registered kind, to ``(code, direction, prob)``."""
    text = spec.strip().lower()
    if text in HEALTHY_TYPES:
        return rules.HEALTHY, 0, 0.0
    name, colon, raw = text.partition(":")
    for code, kind in enumerate(rules.MALFUNCTION_KINDS):
        if code != rules.HEALTHY and kind.name == name and bool(colon) == bool(kind.argument):
            if kind.argument is None:
                return code, 0, 0.0
            return (code, *_argument(spec, kind, raw))
    raise UserError(f"unknown malfunction {spec!r}; use {_forms()}")


def malfunctions_from(spec: Mapping[str, str] | None, n_agents: int) -> Malfunctions:
    """``{"agent_3": "immobile", ...}`` to a :class:`Malfunctions` assignment."""
    kind = np.zeros(n_agents, np.int32)
    direction = np.zeros(n_agents, np.int32)
    prob = np.zeros(n_agents, np.float32)
    form = "give a mapping such as {'agent_3': 'immobile'}"
    if spec is not None and not isinstance(spec, Mapping):
        raise UserError(f"malfunctions {spec!r} is not a mapping of agent to malfunction; {form}")
    for agent, text in (spec or {}).items():
        k = agent_index(agent, n_agents)
        if not isinstance(text, str):
            raise UserError(
                f"malfunction {text!r} of {agent} is not text; use {_forms(healthy=True)}"
            )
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


#: A schedule entry: ``(agent, type, episode)``, or an object with those attributes (the
#: config's ``[[malfunctions]]`` tables).
Entry = tuple[str | int, str, int] | Any


def _entry(entry: Entry) -> tuple[str | int, str, int]:
    if isinstance(entry, tuple):
        return entry
    return entry.agent, entry.type, entry.episode


def schedule_from(entries: Sequence[Entry], n_agents: int) -> Schedule:
    """``[(agent, type, episode), ...]`` (the config's ``[[malfunctions]]``) to a Schedule."""
    rows = []
    for agent, kind_text, episode in map(_entry, entries):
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


def describe_device(malfunctions: Malfunctions) -> dict[str, str]:
    """A device assignment read back: ``{"agent_3": "immobile", "agent_1": "one-way:up",
    "agent_2": "erratic:0.3"}`` for the malfunctioning agents, in agent order."""
    kinds = np.asarray(malfunctions.kind)
    directions = np.asarray(malfunctions.direction)
    probs = np.asarray(malfunctions.prob)
    active = {}
    for k, code in enumerate(kinds.tolist()):
        if code == rules.HEALTHY or not 0 <= code < len(rules.MALFUNCTION_KINDS):
            continue  # a code past the table acts healthy (rules.effective_actions)
        kind = rules.kind_of(code)
        if kind.argument == "direction":
            active[f"agent_{k}"] = f"{kind.name}:{rules.ACTION_NAMES[int(directions[k])]}"
        elif kind.argument == "probability":
            active[f"agent_{k}"] = f"{kind.name}:{float(probs[k]):g}"
        else:
            active[f"agent_{k}"] = kind.name
    return active


def describe(active: Mapping[str, str]) -> str:
    """``{"agent_3": "immobile"}`` -> ``"agent_3 (green) immobile"``; ``"none"`` if empty."""
    if not active:
        return "none"
    return ", ".join(
        f"{agent} ({agent_label(int(agent.removeprefix('agent_')))}) {kind}"
        for agent, kind in active.items()
    )


def is_stochastic(active: Mapping[str, str]) -> bool:
    """Whether any of ``active`` draws at random (``erratic:p`` with ``p > 0``, or a random
    registered kind)."""
    for text in active.values():
        code, _, prob = parse_malfunction(text)
        if rules.kind_of(code).stochastic(prob):
            return True
    return False


@dataclass(frozen=True)
class HostSchedule:
    """The host-side twin of :class:`Schedule`: the same entries, read for the outputs.

    ``entries`` are ``(agent index, type, episode)`` in config order; ``episodes`` is the
    training length (an entry at or past it never happens during training).
    """

    entries: tuple[tuple[int, str, int], ...]
    n_agents: int
    episodes: int

    @classmethod
    def of(cls, entries: Sequence[Entry], n_agents: int, episodes: int) -> HostSchedule:
        rows = []
        for agent, kind, episode in map(_entry, entries):
            parse_malfunction(kind)  # the grammar's errors, as the device form gives them
            rows.append((agent_index(agent, n_agents), kind.strip().lower(), int(episode)))
        return cls(tuple(rows), n_agents, int(episodes))

    def _breaking(self) -> list[tuple[int, str, int]]:
        return [(k, kind, e) for k, kind, e in self.entries if kind not in HEALTHY_TYPES]

    def in_force(self, episode: int) -> dict[str, str]:
        """``{agent: type}`` at ``episode``, as :meth:`Schedule.malfunctions_at` applies them
        (a later entry for the same agent overrides an earlier one)."""
        active: dict[str, str] = {}
        for k, kind, start in self.entries:
            if start <= episode:
                if kind in HEALTHY_TYPES:
                    active.pop(f"agent_{k}", None)
                else:
                    active[f"agent_{k}"] = kind
        return active

    def at_end(self) -> dict[str, str]:
        """The malfunctions in force at the last training episode."""
        return self.in_force(self.episodes - 1)

    def first_malfunction(self) -> int | None:
        """The first malfunction that happens during training (it splits Table I), or None."""
        starts = [e for _, _, e in self._breaking() if e < self.episodes]
        return min(starts) if starts else None

    def breakdowns(self) -> list[tuple[int, list[int]]]:
        """``[(episode, [agent indices])]`` of every entry that breaks an agent during
        training: what ``adapt.events.detection_events`` attributes firings to."""
        by_episode: dict[int, list[int]] = {}
        for k, _, e in self._breaking():
            if e < self.episodes:
                by_episode.setdefault(e, []).append(k)
        return sorted(by_episode.items())
