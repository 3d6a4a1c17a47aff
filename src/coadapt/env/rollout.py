"""The one rollout: an episode of a policy in the grid world, returned as a :class:`Trajectory`.

Training (epsilon-greedy), its greedy test, ``coadapt evaluate``, ``render`` (the GIF is
evaluation episode 0 by construction), plan replays and ``coadapt env demo`` all call
:func:`rollout`; this module only composes :func:`coadapt.env.core.reset` and ``step``.

Keys: step ``t`` uses ``split(key, steps)[t]``, split in three: the first two parts are the
policy's (epsilon-greedy's coin and random action), the third the environment's (an
``erratic`` malfunction's draws). The trajectory always has ``steps`` rows, so it compiles
once; the loop stops when the episode ends (under ``vmap``, when every episode of the batch
has ended), and the rows after the end are masked by ``valid``: their fields are zero and
their states repeat the last state.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from coadapt.env import core, rules
from coadapt.numerics import fixed_order_sum

#: ``policy(keys, obs, state) -> actions``: ``keys`` are the step's two policy keys (shape
#: ``(2, ...)``), ``obs`` the shared observation, ``state`` the environment state (a plan
#: replay reads ``state.time``); ``actions`` is ``(n_agents,)`` int32.
Policy = Callable[[jax.Array, jax.Array, core.EnvState], jax.Array]


@struct.dataclass
class Trajectory:
    """One episode (leading axis: step ``t`` of ``T``; any batch axes come before it)."""

    states: core.EnvState  # leaves (T + 1, ...): the reset state, then the state after each step
    obs: jax.Array  # (T, obs_dim): what the agents saw when choosing step t's actions
    actions: jax.Array  # (T, n) int32: the actions chosen
    effective_actions: jax.Array  # (T, n) int32: the actions a malfunction let through
    rewards: jax.Array  # (T, n) float32
    next_obs: jax.Array  # (T, obs_dim)
    terminated: jax.Array  # (T,) bool: every resource consumed at this step
    truncated: jax.Array  # (T,) bool: max_steps reached at this step without termination
    on_resource: jax.Array  # (T, n) bool: agent on a resource cell after the step
    valid: jax.Array  # (T,) bool: the step happened (the episode had not ended before it)

    def returns(self) -> jax.Array:
        """Per-agent undiscounted return over the valid steps: ``(..., n)``."""
        # Fixed-order: a batch of episodes gives each one the bits it gets alone, for
        # rewards that are not whole numbers too (coadapt.numerics).
        return fixed_order_sum(self.rewards * self.valid[..., None], axis=-2)

    def length(self) -> jax.Array:
        """Steps taken: ``(...)`` int32."""
        return self.valid.sum(axis=-1).astype(jnp.int32)


def rollout(
    key: jax.Array, env_params: core.EnvParams, policy: Policy, steps: int | None = None
) -> Trajectory:
    """One episode of ``policy`` from the reset state, in ``steps`` (default ``max_steps``) rows.

    Pure and jit-able (``policy`` and ``steps`` are static); ``vmap`` it over keys or params.
    """
    steps = env_params.max_steps if steps is None else int(steps)
    obs, state = core.reset(key, env_params)
    keys = jax.random.split(key, steps)

    def act_and_step(obs: jax.Array, state: core.EnvState, step_key: jax.Array) -> tuple:
        parts = jax.random.split(step_key, 3)
        actions = policy(parts[:2], obs, state).astype(jnp.int32)
        next_obs, next_state, reward, terminated, truncated, info = core.step(
            parts[2], state, actions, env_params
        )
        row = {
            "state": next_state,
            "obs": obs,
            "actions": actions,
            "effective_actions": info["effective_actions"],
            "rewards": reward,
            "next_obs": next_obs,
            "terminated": terminated,
            "truncated": truncated,
            "on_resource": info["on_resource"],
            "valid": jnp.bool_(True),
        }
        return next_obs, next_state, terminated | truncated, row

    # Stopping at the episode's end, rather than scanning all ``steps``, makes acting cheap
    # once a policy finishes early (README, "Performance"); the valid rows are the same.
    template = jax.eval_shape(act_and_step, obs, state, key)[3]
    empty = jax.tree_util.tree_map(lambda a: jnp.zeros((steps, *a.shape), a.dtype), template)

    def running(carry: tuple) -> jax.Array:
        t, _, _, done, _ = carry
        return (t < steps) & ~done

    def one_step(carry: tuple) -> tuple:
        t, obs, state, _, rows = carry
        next_obs, next_state, ended, row = act_and_step(obs, state, keys[t])
        # A masked write, not ``buf.at[t].set``: under ``vmap`` ``t`` differs by episode,
        # and XLA's CPU scatter costs more than rewriting these few-kilobyte rows.
        here = jnp.arange(steps) == t
        rows = jax.tree_util.tree_map(
            lambda buf, x: jnp.where(here.reshape(-1, *([1] * x.ndim)), x[None], buf), rows, row
        )
        return t + 1, next_obs, next_state, ended, rows

    taken, _, last, _, out = jax.lax.while_loop(
        running, one_step, (jnp.int32(0), obs, state, jnp.bool_(False), empty)
    )
    after = jnp.arange(steps) >= taken
    stepped = jax.tree_util.tree_map(
        lambda rows, final: jnp.where(after.reshape(-1, *([1] * final.ndim)), final[None], rows),
        out.pop("state"),
        last,
    )
    states = jax.tree_util.tree_map(
        lambda first, rest: jnp.concatenate([first[None], rest]), state, stepped
    )
    return Trajectory(states=states, **out)


def uniform_policy(n_agents: int) -> Policy:
    """Each agent picks one of the five actions uniformly at random."""

    def act(keys: jax.Array, obs: jax.Array, state: core.EnvState) -> jax.Array:
        return jax.random.randint(keys[0], (n_agents,), 0, rules.N_ACTIONS, dtype=jnp.int32)

    return act


@jax.jit
def random_episode(key: jax.Array, env_params: core.EnvParams) -> Trajectory:
    """One episode of :func:`uniform_policy` (``coadapt env demo``), compiled once per layout
    shape."""
    return rollout(key, env_params, uniform_policy(env_params.n_agents))


def plan_policy(plan: jax.Array) -> Policy:
    """Replays ``plan`` (``(P, n)`` joint actions); past its end every agent idles."""
    plan = jnp.asarray(plan, jnp.int32)

    def act(keys: jax.Array, obs: jax.Array, state: core.EnvState) -> jax.Array:
        idle = jnp.full(plan.shape[1:], rules.IDLE, jnp.int32)
        if plan.shape[0] == 0:
            return idle
        row = plan[jnp.minimum(state.time, plan.shape[0] - 1)]
        return jnp.where(state.time < plan.shape[0], row, idle)

    return act


def episode_states(trajectory: Trajectory) -> list[core.EnvState]:
    """On the host: the reset state, then the state after each step taken (one unbatched
    trajectory), as the renderers take them."""
    taken = int(np.asarray(trajectory.valid).sum())
    return [
        jax.tree_util.tree_map(lambda leaf, t=t: leaf[t], trajectory.states)
        for t in range(taken + 1)
    ]
