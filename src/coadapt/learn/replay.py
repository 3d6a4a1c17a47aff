"""A fixed-size ring replay memory of per-agent transitions, as a pytree (jit/vmap-safe).

It stores each agent's own reward; the team reward is formed at update time from the
relational network in force (the authors' framework diagram, "Relations" box).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Replay:
    obs: jax.Array  # (C, obs_dim) float32; also the mixers' global state
    actions: jax.Array  # (C, n) int32
    rewards: jax.Array  # (C, n) float32, per agent
    next_obs: jax.Array  # (C, obs_dim)
    terminated: jax.Array  # (C,) bool; truncation is not stored, so it bootstraps
    ptr: jax.Array  # () int32, next write position
    size: jax.Array  # () int32, filled entries

    @property
    def capacity(self) -> int:
        return self.obs.shape[0]


#: The fields of a stored step (and of a sampled batch).
FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")


def _draw(
    replay: Replay | EpisodeReplay, key: jax.Array, batch_size: int, fields: tuple[str, ...]
) -> dict[str, jax.Array]:
    """``batch_size`` uniform draws, with replacement, from the filled slots."""
    index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(replay.size, 1))
    return {f: getattr(replay, f)[index] for f in fields}


def replay_init(capacity: int, obs_dim: int, n_agents: int) -> Replay:
    return Replay(
        obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        actions=jnp.zeros((capacity, n_agents), jnp.int32),
        rewards=jnp.zeros((capacity, n_agents), jnp.float32),
        next_obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        terminated=jnp.zeros((capacity,), bool),
        ptr=jnp.int32(0),
        size=jnp.int32(0),
    )


def replay_add(replay: Replay, batch: dict[str, jax.Array], valid: jax.Array) -> Replay:
    """Append the rows of ``batch`` (leading axis T) where ``valid``; wraps around."""
    cap = replay.capacity
    offset = jnp.cumsum(valid.astype(jnp.int32)) - 1
    # Rows that are not valid get an out-of-range index and are dropped by the scatter.
    index = jnp.where(valid, (replay.ptr + offset) % cap, cap)
    added = valid.sum().astype(jnp.int32)

    def put(buf: jax.Array, rows: jax.Array) -> jax.Array:
        return buf.at[index].set(rows.astype(buf.dtype), mode="drop")

    return dataclasses.replace(
        replay,
        **{f: put(getattr(replay, f), batch[f]) for f in FIELDS},
        ptr=(replay.ptr + added) % cap,
        size=jnp.minimum(replay.size + added, cap),
    )


def replay_sample(replay: Replay, key: jax.Array, batch_size: int) -> dict[str, jax.Array]:
    """``batch_size`` uniform draws, with replacement, from the filled part."""
    return _draw(replay, key, batch_size, FIELDS)


@struct.dataclass
class EpisodeReplay:
    """A ring of whole episodes, padded to ``T`` steps, with a validity mask (EPyMARL's unit).

    ``learning.sample_unit = "episode"``: a batch is ``b`` whole episodes and the loss averages
    over their valid steps only.
    """

    obs: jax.Array  # (E, T, obs_dim) float32
    actions: jax.Array  # (E, T, n) int32
    rewards: jax.Array  # (E, T, n) float32
    next_obs: jax.Array  # (E, T, obs_dim)
    terminated: jax.Array  # (E, T) bool
    valid: jax.Array  # (E, T) bool: steps before the episode ended
    ptr: jax.Array  # () int32, next episode slot
    size: jax.Array  # () int32, filled episode slots

    @property
    def capacity(self) -> int:
        return self.obs.shape[0]


def episode_replay_init(episodes: int, steps: int, obs_dim: int, n_agents: int) -> EpisodeReplay:
    return EpisodeReplay(
        obs=jnp.zeros((episodes, steps, obs_dim), jnp.float32),
        actions=jnp.zeros((episodes, steps, n_agents), jnp.int32),
        rewards=jnp.zeros((episodes, steps, n_agents), jnp.float32),
        next_obs=jnp.zeros((episodes, steps, obs_dim), jnp.float32),
        terminated=jnp.zeros((episodes, steps), bool),
        valid=jnp.zeros((episodes, steps), bool),
        ptr=jnp.int32(0),
        size=jnp.int32(0),
    )


def episode_replay_add(
    replay: EpisodeReplay, batch: dict[str, jax.Array], valid: jax.Array
) -> EpisodeReplay:
    """Store one episode (leading axis T) in the oldest slot."""
    slot = replay.ptr

    def put(buf: jax.Array, rows: jax.Array) -> jax.Array:
        return buf.at[slot].set(rows.astype(buf.dtype))

    return dataclasses.replace(
        replay,
        **{f: put(getattr(replay, f), batch[f]) for f in FIELDS},
        valid=put(replay.valid, valid),
        ptr=(slot + 1) % replay.capacity,
        size=jnp.minimum(replay.size + 1, replay.capacity),
    )


def episode_replay_sample(
    replay: EpisodeReplay, key: jax.Array, batch_size: int
) -> dict[str, jax.Array]:
    """``batch_size`` whole episodes, uniform with replacement: fields ``(b, T, ...)``."""
    return _draw(replay, key, batch_size, (*FIELDS, "valid"))
