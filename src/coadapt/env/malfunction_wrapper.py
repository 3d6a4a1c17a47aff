"""Malfunctions for any JaxMARL ``MultiAgentEnv`` with discrete actions: a wrapper that
replaces a broken agent's chosen action before the env sees it (the paper's failures, section
"Experiments", taken beyond the grid world).

A :class:`Breakdowns` schedule says, per agent, from which episode it is broken and how:

* ``fixed``: its action is always ``action`` (``immobile`` is the env's no-op);
* ``erratic``: with probability ``p`` a uniformly random action instead of its own;
* ``subset``: its own action if it is one of ``allowed``, else a random one of those.

The schedule is data in the state (:class:`MalfunctionState`), as the episode count is: a
new schedule (:meth:`MalfunctionWrapper.with_breakdowns`) or one per vmapped env never
recompiles, and agents break together or staggered by their own start episodes. The episode
count rises at every automatic reset (``dones["__all__"]``). The grid world's push-aware
``immobile`` and its ``one-way`` stay native (:mod:`coadapt.env.rules`): an immobile robot
there can still be pushed, which no action replacement expresses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from coadapt.errors import UserError

#: The kinds of :class:`Breakdowns`, by code (0: healthy).
KINDS = ("healthy", "fixed", "erratic", "subset")
HEALTHY, FIXED, ERRATIC, SUBSET = range(len(KINDS))


@struct.dataclass
class Breakdowns:
    """Per agent (leading axis ``n``): ``start`` (the first broken episode; -1: never),
    ``kind`` (a :data:`KINDS` code), ``action`` (``fixed``), ``p`` (``erratic``) and
    ``allowed`` ((n, actions) bool, ``subset``)."""

    start: jax.Array
    kind: jax.Array
    action: jax.Array
    p: jax.Array
    allowed: jax.Array


@struct.dataclass
class MalfunctionState:
    """The wrapped env's state, the episodes ended so far, and the schedule in force."""

    env_state: Any
    episode: jax.Array  # () int32
    breakdowns: Breakdowns


class MalfunctionWrapper:
    """``env`` with :class:`Breakdowns` applied to the actions it is given; the rest of its API
    (``agents``, spaces, ``get_obs`` and ``get_avail_actions`` of the wrapped state, any other
    attribute) is the env's."""

    def __init__(self, env: Any, breakdowns: Mapping[str, Mapping[str, Any]] | None = None):
        self._env = env
        self.agents: list[str] = list(env.agents)
        self.num_agents = len(self.agents)
        counts = {int(env.action_space(a).n) for a in self.agents}
        if len(counts) != 1:
            raise UserError("MalfunctionWrapper needs one discrete action count for all agents")
        self.num_actions = counts.pop()
        self.breakdowns = self.schedule(breakdowns or {})

    def schedule(self, spec: Mapping[str, Mapping[str, Any]]) -> Breakdowns:
        """A :class:`Breakdowns` from ``{agent: {"kind": ..., "episode": e, ...}}``, e.g.
        ``{"agent_1": {"kind": "fixed", "action": 0, "episode": 100}}``; other agents healthy."""
        n = self.num_agents
        start, kind = np.full(n, -1, np.int32), np.zeros(n, np.int32)
        action, p = np.zeros(n, np.int32), np.zeros(n, np.float32)
        allowed = np.ones((n, self.num_actions), bool)
        for agent, entry in spec.items():
            if agent not in self.agents:
                raise UserError(f"unknown agent {agent!r}; use one of {', '.join(self.agents)}")
            name = entry.get("kind")
            if name not in KINDS[1:]:
                raise UserError(f"{agent}: unknown kind {name!r}; use fixed, erratic or subset")
            i = self.agents.index(agent)
            start[i], kind[i] = int(entry.get("episode", 0)), KINDS.index(name)
            if name == "fixed":
                action[i] = self._action(agent, entry.get("action"))
            elif name == "erratic":
                p[i] = float(entry.get("p", -1.0))
                if not 0.0 <= p[i] <= 1.0:
                    raise UserError(f"{agent}: erratic needs p in [0, 1], got {entry.get('p')!r}")
            else:
                chosen = [self._action(agent, a) for a in entry.get("allowed", ())]
                if not chosen:
                    raise UserError(f"{agent}: subset needs a non-empty list of allowed actions")
                allowed[i] = np.isin(np.arange(self.num_actions), chosen)
        return Breakdowns(
            start=jnp.asarray(start),
            kind=jnp.asarray(kind),
            action=jnp.asarray(action),
            p=jnp.asarray(p),
            allowed=jnp.asarray(allowed),
        )

    def _action(self, agent: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"{agent}: an action is a whole number, got {value!r}")
        if not 0 <= value < self.num_actions:
            raise UserError(f"{agent}: action {value} is not in 0..{self.num_actions - 1}")
        return value

    def reset(self, key: jax.Array) -> tuple[dict[str, jax.Array], MalfunctionState]:
        obs, env_state = self._env.reset(key)
        return obs, MalfunctionState(env_state, jnp.int32(0), self.breakdowns)

    def with_breakdowns(self, state: MalfunctionState, breakdowns: Breakdowns) -> MalfunctionState:
        """``state`` under another schedule (data: nothing recompiles)."""
        return dataclasses.replace(state, breakdowns=breakdowns)

    def effective_actions(
        self, key: jax.Array, state: MalfunctionState, actions: Sequence[jax.Array]
    ) -> jax.Array:
        """The ``(n,)`` actions the env receives for the chosen ``actions`` (agent order)."""
        plan = state.breakdowns
        chosen = jnp.stack([jnp.asarray(a, jnp.int32) for a in actions])
        broken = (plan.start >= 0) & (state.episode >= plan.start)
        draw, flip, pick = jax.random.split(key, 3)
        uniform = jax.random.randint(draw, chosen.shape, 0, self.num_actions)
        erratic = jnp.where(jax.random.uniform(flip, chosen.shape) < plan.p, uniform, chosen)
        # One allowed action per agent, uniformly (Gumbel-max over the allowed ones).
        noise = jax.random.gumbel(pick, plan.allowed.shape)
        some_allowed = jnp.argmax(jnp.where(plan.allowed, noise, -jnp.inf), axis=-1)
        kept = jnp.take_along_axis(plan.allowed, chosen[:, None], axis=-1)[:, 0]
        subset = jnp.where(kept, chosen, some_allowed)
        out = jnp.select(
            [plan.kind == FIXED, plan.kind == ERRATIC, plan.kind == SUBSET],
            [plan.action, erratic, subset],
            chosen,
        )
        return jnp.where(broken, out, chosen).astype(jnp.int32)

    def step(
        self, key: jax.Array, state: MalfunctionState, actions: Mapping[str, jax.Array]
    ) -> tuple[Any, MalfunctionState, Any, Any, Any]:
        key, act_key = jax.random.split(key)
        effective = self.effective_actions(act_key, state, [actions[a] for a in self.agents])
        given = {a: effective[i] for i, a in enumerate(self.agents)}
        obs, env_state, rewards, dones, infos = self._env.step(key, state.env_state, given)
        episode = state.episode + jnp.asarray(dones["__all__"], jnp.int32)
        infos = {**infos, "effective_actions": effective} if isinstance(infos, dict) else infos
        return obs, MalfunctionState(env_state, episode, state.breakdowns), rewards, dones, infos

    def get_obs(self, state: MalfunctionState) -> Any:
        return self._env.get_obs(state.env_state)

    def get_avail_actions(self, state: MalfunctionState) -> Any:
        return self._env.get_avail_actions(state.env_state)

    def __getattr__(self, name: str) -> Any:
        if name == "_env":  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self._env, name)
