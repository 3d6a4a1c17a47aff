"""The functional core of the multi-robot grid world (paper, section "Environment").

``reset(key, params) -> (obs, state)`` and
``step(key, state, actions, params) -> (obs, state, rewards, terminated, truncated, info)``
are pure functions over immutable pytrees. ``actions`` and ``rewards`` are per-agent arrays of
shape ``(n_agents,)``; the wrappers turn them into per-agent dicts.

Observation (the same for every agent, and also the mixers' global ``state``): a float32
vector of length ``2 * n_agents + n_resources``: each agent's ``(row / (H - 1), col / (W - 1))``
in agent order, then each resource's availability (1.0 unconsumed, 0.0 consumed).
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

# Agent ids, labels and colours live in coadapt/agents.py (no JAX); re-exported here.
from coadapt.agents import AGENT_COLORS as AGENT_COLORS
from coadapt.agents import AGENT_LABELS as AGENT_LABELS
from coadapt.agents import agent_color as agent_color
from coadapt.agents import agent_ids as agent_ids
from coadapt.agents import agent_index as agent_index
from coadapt.agents import agent_label as agent_label
from coadapt.env import rules
from coadapt.env.layouts import Layout, default_max_steps, get_layout

# The malfunction grammar and its device form live in env/malfunctions.py; re-exported here,
# where the environment's API has always offered them.
from coadapt.env.malfunctions import DIRECTION_NAMES as DIRECTION_NAMES
from coadapt.env.malfunctions import Malfunctions as Malfunctions
from coadapt.env.malfunctions import malfunctions_from as malfunctions_from
from coadapt.env.malfunctions import parse_malfunction as parse_malfunction
from coadapt.errors import UserError


@struct.dataclass
class EnvParams:
    """Everything that defines an instance. Shapes and sizes are static; the rest is data."""

    height: int = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)
    n_agents: int = struct.field(pytree_node=False)
    n_resources: int = struct.field(pytree_node=False)
    max_steps: int = struct.field(pytree_node=False)
    agent_starts: jax.Array  # (n, 2) int32
    resources: jax.Array  # (R, 2) int32
    resource_reward: jax.Array  # () float32, +10 in the paper
    step_penalty: jax.Array  # () float32, 1 in the paper (per unconsumed resource per step)
    malfunctions: Malfunctions

    @property
    def obs_dim(self) -> int:
        return 2 * self.n_agents + self.n_resources

    def with_malfunctions(self, malfunctions: Malfunctions) -> EnvParams:
        return dataclasses.replace(self, malfunctions=malfunctions)


@struct.dataclass
class EnvState:
    positions: jax.Array  # (n, 2) int32
    consumed: jax.Array  # (R,) bool
    time: jax.Array  # () int32, steps taken


#: The longest episode: the step counter is an int32.
MAX_STEPS = 2**31 - 1


def integer_value(value: Any) -> int | None:
    """``value`` as a Python int where it is an integer (Python, NumPy or a concrete JAX
    scalar), else None: never a bool, never a float cut short."""
    if isinstance(value, bool):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


def _whole(value: Any, name: str) -> int:
    """``value`` as an int: an integer, or a float that is one (25.0), never 2.5 cut short."""
    whole = integer_value(value)
    if whole is None and isinstance(value, float) and value.is_integer():
        whole = int(value)
    if whole is None:
        raise UserError(f"{name} must be a whole number, got {value!r}")
    return whole


def _finite(value: Any, name: str) -> None:
    """Refuse a value that is not a finite number: a NaN reward would make every return NaN.
    A traced value (params built under jit or vmap) is data, checked by nobody."""
    if isinstance(value, jax.core.Tracer):
        return
    try:
        if isinstance(value, str | bytes | bool):
            raise TypeError
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number):
        raise UserError(f"{name} must be a finite number, got {value!r}")


def make_params(
    layout: str | Layout = "paper",
    max_steps: int | None = None,
    malfunctions: Mapping[str, str] | None = None,
    resource_reward: float = 10.0,
    step_penalty: float = 1.0,
) -> EnvParams:
    """Build an instance; defaults are the paper's (4x4, 4 agents, 4 resources, 25 steps)."""
    lay = get_layout(layout)
    steps = default_max_steps(lay) if max_steps is None else _whole(max_steps, "max_steps")
    for name, value in (("resource_reward", resource_reward), ("step_penalty", step_penalty)):
        _finite(value, name)
    if steps < 1:
        raise UserError(f"max_steps must be at least 1, got {steps}")
    if steps > MAX_STEPS:
        raise UserError(f"max_steps must be at most {MAX_STEPS:,} (an int32 count), got {steps}")
    return EnvParams(
        height=lay.height,
        width=lay.width,
        n_agents=lay.n_agents,
        n_resources=lay.n_resources,
        max_steps=steps,
        agent_starts=jnp.asarray(lay.agent_starts, jnp.int32),
        resources=jnp.asarray(lay.resources, jnp.int32),
        resource_reward=jnp.float32(resource_reward),
        step_penalty=jnp.float32(step_penalty),
        malfunctions=malfunctions_from(malfunctions, lay.n_agents),
    )


def observe(state: EnvState, params: EnvParams) -> jax.Array:
    """The flat observation described in the module docstring."""
    scale = jnp.array([max(params.height - 1, 1), max(params.width - 1, 1)], dtype=jnp.float32)
    pos = (state.positions.astype(jnp.float32) / scale).reshape(-1)
    return jnp.concatenate([pos, (~state.consumed).astype(jnp.float32)])


def reset(key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
    """Start an episode at the layout's start cells. ``key`` is unused: starts are fixed."""
    del key
    state = EnvState(
        positions=params.agent_starts,
        consumed=jnp.zeros(params.n_resources, bool),
        time=jnp.int32(0),
    )
    return observe(state, params), state


def _joint_actions(actions: Any, n_agents: int) -> jax.Array:
    """``actions`` as ``(n,)`` int32. The shape and an integer dtype are checked as the step is
    traced (both are static); a value outside 0..4, which jit cannot refuse, acts as idle
    rather than index the move table from its end."""
    joint = jnp.asarray(actions)
    if joint.shape != (n_agents,):
        raise UserError(
            f"actions have shape {joint.shape}; give one integer action 0..4 per agent, shape "
            f"({n_agents},)"
        )
    if not jnp.issubdtype(joint.dtype, jnp.integer):
        raise UserError(
            f"actions have dtype {joint.dtype}; give integers 0 up, 1 down, 2 left, 3 right or "
            "4 idle"
        )
    # Compared before the cast: an int64 2**32 + 3 would wrap to 3, a move.
    valid = (joint >= 0) & (joint < rules.N_ACTIONS)
    return jnp.where(valid, joint, rules.IDLE).astype(jnp.int32)


def step(
    key: jax.Array, state: EnvState, actions: jax.Array, params: EnvParams
) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
    """One step: effective actions, moves and pushes, consumption, penalty, episode end.

    Termination (every resource consumed) and truncation (``max_steps`` reached without
    termination) are kept apart so that learners bootstrap on truncation.
    """
    m = params.malfunctions
    actions = _joint_actions(actions, params.n_agents)
    effective = rules.effective_actions(key, actions, m.kind, m.direction, m.prob)
    positions = rules.resolve_moves(state.positions, effective, params.height, params.width)
    rewards, consumed, eaten, on_resource = rules.consume_and_reward(
        positions, params.resources, state.consumed, params.resource_reward, params.step_penalty
    )
    time = state.time + 1
    left = (~consumed).sum().astype(jnp.int32)
    terminated = left == 0
    truncated = (time >= params.max_steps) & ~terminated
    new_state = EnvState(positions=positions, consumed=consumed, time=time)
    info = {
        "positions": positions,
        "on_resource": on_resource,
        "consumed": eaten,
        "resources_left": left,
        "effective_actions": effective,
    }
    return observe(new_state, params), new_state, rewards, terminated, truncated, info


def reward_bounds(params: EnvParams) -> tuple[float, float]:
    """Per-agent, per-step reward bounds: ``[-penalty * R, reward * R]``."""
    r = float(params.n_resources)
    return -float(params.step_penalty) * r, float(params.resource_reward) * r
