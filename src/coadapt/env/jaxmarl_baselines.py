"""JaxMARL's Q-learning baselines on the grid world: their rollout manager, fixed for it.

JaxMARL's IQL, VDN and QMIX scripts (``baselines/QLearning`` in JaxMARL's repository, not in
its wheel) step their env through ``jaxmarl.wrappers.baselines.CTRolloutManager``, which they
build themselves inside ``make_train``. On :class:`~coadapt.env.jaxmarl_env.GridWorldJaxMARL`
that manager has two faults, and :class:`GridWorldRolloutManager`, a drop-in subclass, mends
both:

- The stock ``wrapped_step`` sets a done agent's observation to zeros, one-hot agent id
  included. Env steps reset an ended episode themselves, so that observation is the next
  episode's first: every auto-reset episode then starts with all agents seeing the same zeros,
  and agents that share parameters make the same first move. This manager keeps it.
- The stock global state (``obs["__all__"]``) concatenates the agents' observations: ``n``
  copies of the world state here, since every agent observes the whole world. This manager
  gives the mixer the ``2 n + R`` values once.

Timeouts stay terminal: the manager returns one ``dones`` (``terminated or truncated``,
JaxMARL's convention), which the baselines read as the end of the return and use to reset their
recurrent state, and after a done the next observation is the next episode's first, so a manager
that hid a timeout from ``dones`` would make them bootstrap from the wrong state.
``infos["truncated"]`` passes through unchanged, for a learner that reads it.

This module needs jaxmarl (``pip install 'coadapt[jaxmarl]'``); the rest of
:mod:`coadapt.env` does not import it.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax

from coadapt.env.jaxmarl_env import GridWorldJaxMARL

try:
    from jaxmarl.wrappers.baselines import CTRolloutManager, JaxMARLWrapper
except ImportError as exc:  # pragma: no cover - the dev extra installs jaxmarl
    raise ImportError(
        "coadapt.env.jaxmarl_baselines needs jaxmarl: pip install 'coadapt[jaxmarl]'"
    ) from exc

__all__ = ["GridWorldRolloutManager"]


def unwrapped(env: Any) -> Any:
    """The env inside any number of JaxMARL wrappers (``LogWrapper`` and the like)."""
    while isinstance(env, JaxMARLWrapper):
        env = env._env
    return env


class GridWorldRolloutManager(CTRolloutManager):
    """JaxMARL's ``CTRolloutManager`` that keeps the reset observation and gives the state once.

    Same constructor and methods as the stock manager, so a baseline script takes it with one
    changed import (``... import GridWorldRolloutManager as CTRolloutManager``). On a
    :class:`~coadapt.env.jaxmarl_env.GridWorldJaxMARL`, bare or inside JaxMARL's wrappers:

    - ``batch_step`` returns each agent's real observation on every step, the first observation
      of an auto-reset episode (returned by the step that ends the one before) included;
    - ``obs["__all__"]`` is the env's ``2 n + R`` global state (12 values in the paper's world),
      on reset and on every step.

    On any other env it is the stock manager, unchanged.
    """

    def __init__(
        self,
        env: Any,
        batch_size: int,
        training_agents: list[str] | None = None,
        preprocess_obs: bool = True,
    ) -> None:
        super().__init__(env, batch_size, training_agents, preprocess_obs)
        #: Whether this manager's fixes apply (the env is a GridWorldJaxMARL).
        self.is_grid_world = isinstance(unwrapped(env), GridWorldJaxMARL)
        if self.is_grid_world:
            self.global_state = self.world_state

    def world_state(self, obs: dict[str, jax.Array], state: Any) -> jax.Array:
        """The env's global state, once: every agent observes it (``GridWorldJaxMARL``)."""
        del state
        return obs[self.agents[0]]

    @partial(jax.jit, static_argnums=0)
    def wrapped_step(self, key: jax.Array, state: Any, actions: dict[str, jax.Array]) -> Any:
        """One step of one env: the stock step without zeroing a done agent's observation."""
        if not self.is_grid_world:
            return super().wrapped_step(key, state, actions)
        raw, state, rewards, dones, infos = self._env.step(key, state, actions)
        if self.preprocess_obs:  # flattened, padded, with the one-hot agent id
            obs = {a: self._preprocess_obs(raw[a], self.agents_one_hot[a]) for a in self.agents}
        else:
            obs = dict(raw)
        obs["__all__"] = self.global_state(raw, state)
        rewards = {**rewards, "__all__": self.global_reward(rewards)}
        return obs, state, rewards, dones, infos
