"""The grid world as a JaxMARL ``MultiAgentEnv`` over the same core (paper, section "Environment").

JaxMARL's API: ``reset(key) -> (obs, state)`` and
``step(key, state, actions) -> (obs, state, rewards, dones, infos)``, all per-agent dicts keyed
``agent_0 .. agent_{n-1}``; ``dones`` adds ``"__all__"``, and ``step`` resets an ended episode
itself. Both are pure and jitted, so JaxMARL's wrappers (``LogWrapper``, the
``CTRolloutManager`` of its Q-learning baselines) and ``jax.vmap`` run on them.

The malfunctions are data, in the state (:class:`JaxMARLState`): ``reset`` starts from the
env's own assignment, ``state.replace(malfunctions=...)`` changes it without recompiling (for
example the paper's mid-training failure, or one assignment per vmapped env), and the
automatic reset keeps it, as a broken robot stays broken.

With ``jaxmarl`` installed (``pip install coadapt[jaxmarl]``) the class subclasses its
``MultiAgentEnv`` and uses its spaces, which its wrappers check for; without it the class keeps
the same API with small local spaces, so nothing here needs jaxmarl.

:func:`make` names the env as ``jaxmarl.make`` names its own, with the Gymnasium ids
(:data:`coadapt.GYM_IDS`), and passes every other id on to ``jaxmarl.make``: JaxMARL 0.2's
``make`` is a fixed chain of names, so it cannot be taught a new one (docs/interop.md).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import warnings
from collections.abc import Mapping
from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

import coadapt
from coadapt.env import core, rules
from coadapt.errors import UserError


class Discrete:
    """A jittable ``Discrete(n)`` with JaxMARL's interface (used when jaxmarl is absent)."""

    def __init__(self, num_categories: int, dtype: Any = jnp.int32) -> None:
        self.n = int(num_categories)
        self.shape: tuple[int, ...] = ()
        self.dtype = dtype

    def sample(self, rng: jax.Array) -> jax.Array:
        return jax.random.randint(rng, self.shape, 0, self.n).astype(self.dtype)

    def contains(self, x: jax.Array) -> jax.Array:
        return jnp.logical_and(x >= 0, x < self.n)


class Box:
    """A jittable ``Box(low, high, shape)`` with JaxMARL's interface (used when jaxmarl is
    absent)."""

    def __init__(self, low: float, high: float, shape: tuple[int, ...], dtype: Any = jnp.float32):
        self.low, self.high, self.shape, self.dtype = low, high, tuple(shape), dtype

    def sample(self, rng: jax.Array) -> jax.Array:
        return jax.random.uniform(rng, self.shape, minval=self.low, maxval=self.high).astype(
            self.dtype
        )

    def contains(self, x: jax.Array) -> jax.Array:
        return jnp.logical_and(jnp.all(x >= self.low), jnp.all(x <= self.high))


class _NoBase:
    """Stands in for ``jaxmarl``'s ``MultiAgentEnv`` when it is not installed."""


def _jaxmarl_parts() -> tuple[type, type, type, bool]:
    """JaxMARL's ``MultiAgentEnv``, ``Discrete`` and ``Box`` if it imports, else local ones."""
    if importlib.util.find_spec("jaxmarl") is None:
        return _NoBase, Discrete, Box, False
    try:
        from jaxmarl.environments import spaces as jm_spaces
        from jaxmarl.environments.multi_agent_env import MultiAgentEnv
    except Exception as exc:  # an installed but broken jaxmarl must not break this env
        warnings.warn(
            f"jaxmarl is installed but does not import ({exc}); GridWorldJaxMARL uses its own "
            "spaces, which JaxMARL's CTRolloutManager rejects. Reinstall with "
            "pip install 'coadapt[jaxmarl]'",
            stacklevel=2,
        )
        return _NoBase, Discrete, Box, False
    return MultiAgentEnv, jm_spaces.Discrete, jm_spaces.Box, True


if TYPE_CHECKING:
    _Base = object
    _Discrete, _Box = Discrete, Box
    HAVE_JAXMARL = False
else:
    _Base, _Discrete, _Box, HAVE_JAXMARL = _jaxmarl_parts()


@struct.dataclass
class JaxMARLState:
    """The core's state plus the malfunction assignment, which travels as data."""

    world: core.EnvState
    malfunctions: core.Malfunctions

    @property
    def step(self) -> jax.Array:
        """Steps taken in this episode (JaxMARL's ``State.step``)."""
        return self.world.time


class GridWorldJaxMARL(_Base):
    """The grid world as a JaxMARL ``MultiAgentEnv``.

    Every agent observes the same ``2 n + R`` float32 vector (:func:`coadapt.env.core.observe`),
    which is also the global state. For JaxMARL's Q-learning baselines use
    :class:`coadapt.env.jaxmarl_baselines.GridWorldRolloutManager` in place of their
    ``CTRolloutManager``: it gives the mixer this state once (the stock manager concatenates all
    the observations) and keeps the first observation of every auto-reset episode (the stock
    manager zeroes it). Rewards are per agent, as in the paper; the manager adds their sum as
    ``rewards["__all__"]``.

    ``dones[a]`` is ``terminated | truncated`` (JaxMARL's convention); ``infos["truncated"]``
    tells the two apart for learners that bootstrap on a timeout. Every info value has shape
    ``(n_agents,)``, as JaxMARL's baselines mask infos with ``LogWrapper``'s
    ``returned_episode``: ``consumed`` (resources each agent consumed this step),
    ``on_resource``, ``effective_action``, ``resources_left`` and ``truncated``.
    """

    def __init__(
        self,
        layout: str = "paper",
        max_steps: int | None = None,
        malfunctions: Mapping[str, str] | None = None,
        resource_reward: float = 10.0,
        step_penalty: float = 1.0,
    ) -> None:
        self.params = core.make_params(
            layout,
            max_steps=max_steps,
            malfunctions=malfunctions,
            resource_reward=resource_reward,
            step_penalty=step_penalty,
        )
        n = self.params.n_agents
        # What JaxMARL's MultiAgentEnv.__init__ sets, without calling it: its signature is
        # not part of the API this class promises.
        self.num_agents = n
        self.agents = core.agent_ids(n)
        self.observation_spaces = {
            a: _Box(0.0, 1.0, (self.params.obs_dim,), jnp.float32) for a in self.agents
        }
        self.action_spaces = {a: _Discrete(rules.N_ACTIONS) for a in self.agents}

    # --- the JaxMARL API -------------------------------------------------------------------

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key: jax.Array) -> tuple[dict[str, jax.Array], JaxMARLState]:
        """Start an episode with the env's own malfunction assignment."""
        return self.reset_with(key, self.params.malfunctions)

    @partial(jax.jit, static_argnums=(0,))
    def reset_with(
        self, key: jax.Array, malfunctions: core.Malfunctions
    ) -> tuple[dict[str, jax.Array], JaxMARLState]:
        """Start an episode with ``malfunctions`` (e.g. from :meth:`malfunctions`)."""
        obs, world = core.reset(key, self.params)
        return self._per_agent(obs), JaxMARLState(world=world, malfunctions=malfunctions)

    @partial(jax.jit, static_argnums=(0,))
    def step(
        self,
        key: jax.Array,
        state: JaxMARLState,
        actions: Mapping[str, jax.Array],
        reset_state: JaxMARLState | None = None,
    ) -> tuple[
        dict[str, jax.Array], JaxMARLState, dict[str, jax.Array], dict[str, jax.Array], dict
    ]:
        """One joint step; an ended episode is replaced by a fresh one (or ``reset_state``)
        that keeps the state's malfunctions. Rewards, dones and infos are the ended step's."""
        key, key_reset = jax.random.split(key)
        obs_step, state_step, rewards, dones, infos = self.step_env(key, state, actions)
        if reset_state is None:
            obs_reset, state_reset = self.reset_with(key_reset, state.malfunctions)
        else:
            obs_reset, state_reset = self.get_obs(reset_state), reset_state
        done = dones["__all__"]
        state_out = jax.tree.map(lambda r, s: jnp.where(done, r, s), state_reset, state_step)
        obs_out = jax.tree.map(lambda r, s: jnp.where(done, r, s), obs_reset, obs_step)
        return obs_out, state_out, rewards, dones, infos

    def step_env(
        self, key: jax.Array, state: JaxMARLState, actions: Mapping[str, jax.Array]
    ) -> tuple[
        dict[str, jax.Array], JaxMARLState, dict[str, jax.Array], dict[str, jax.Array], dict
    ]:
        """One :func:`coadapt.env.core.step` under the state's malfunctions, no reset."""
        if not isinstance(actions, Mapping):
            raise UserError(
                f"actions must be a dict of agent to action, e.g. {{'{self.agents[0]}': 4, ...}}; "
                f"got {'an array' if hasattr(actions, 'shape') else type(actions).__name__}"
            )
        missing = [a for a in self.agents if a not in actions]
        unknown = [str(a) for a in actions if a not in self.agents]
        if missing or unknown:
            raise UserError(
                f"no action for {', '.join(missing)}; " * bool(missing)
                + f"no agent {', '.join(unknown)}; " * bool(unknown)
                + f"give an action 0..4 for every agent ({', '.join(self.agents)})"
            )
        # Checked per agent, before stacking promotes a bool or a float: neither is cut to a move.
        # (core.step makes a value outside 0..4, which jit cannot refuse, idle.)
        values = [jnp.asarray(actions[a]) for a in self.agents]
        for agent, value in zip(self.agents, values, strict=True):
            if value.shape != () or not jnp.issubdtype(value.dtype, jnp.integer):
                raise UserError(
                    f"the action of {agent} is a {value.dtype} of shape {value.shape}; give one "
                    "integer 0 up, 1 down, 2 left, 3 right or 4 idle"
                )
        joint = jnp.stack(values)
        params = self.params.with_malfunctions(state.malfunctions)
        obs, world, rewards, terminated, truncated, info = core.step(
            key, state.world, joint, params
        )
        done = terminated | truncated
        dones = {a: done for a in self.agents}
        dones["__all__"] = done
        n = self.num_agents
        infos = {
            "consumed": info["consumed"],
            "on_resource": info["on_resource"],
            "effective_action": info["effective_actions"],
            "resources_left": jnp.full((n,), info["resources_left"]),
            "truncated": jnp.full((n,), truncated),
        }
        new_state = JaxMARLState(world=world, malfunctions=state.malfunctions)
        per_agent_rewards = {a: rewards[k] for k, a in enumerate(self.agents)}
        return self._per_agent(obs), new_state, per_agent_rewards, dones, infos

    def get_obs(self, state: JaxMARLState) -> dict[str, jax.Array]:
        return self._per_agent(core.observe(state.world, self.params))

    @partial(jax.jit, static_argnums=(0,))
    def get_avail_actions(self, state: JaxMARLState) -> dict[str, jax.Array]:
        """Every action is always available (a malfunction changes what it does, not whether
        it may be chosen)."""
        del state
        return {a: jnp.ones(rules.N_ACTIONS, bool) for a in self.agents}

    def observation_space(self, agent: str) -> Any:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        return self.action_spaces[agent]

    @property
    def name(self) -> str:
        return type(self).__name__

    @property
    def agent_classes(self) -> dict[str, list[str]]:
        """One class: the robots are alike (their malfunctions are data, not classes)."""
        return {"robot": list(self.agents)}

    # --- helpers ---------------------------------------------------------------------------

    def malfunctions(self, spec: Mapping[str, str] | None) -> core.Malfunctions:
        """``{"agent_3": "immobile"}`` as data for :meth:`reset_with` or ``state.replace``."""
        return core.malfunctions_from(spec, self.num_agents)

    def set_malfunctions(self, state: Any, malfunctions: Mapping[str, str] | Any) -> Any:
        """``state`` with a new malfunction assignment in every (batched) env, no recompile.

        ``state`` is this env's :class:`JaxMARLState` or a wrapper's state holding it as
        ``env_state`` (JaxMARL's ``LogWrapper``), batched or not; ``malfunctions`` is a mapping
        such as ``{"agent_3": "immobile"}``, ``None`` (all healthy) or a
        :class:`~coadapt.env.core.Malfunctions`. Through a wrapper call it as
        ``wrapped.set_malfunctions(state, ...)``: JaxMARL's wrappers forward attributes.
        """
        if isinstance(state, JaxMARLState):
            m = malfunctions
            if not isinstance(m, core.Malfunctions):
                m = self.malfunctions(m)
            # One assignment for every env of a batch, or already one per env.
            shape = jnp.shape(state.world.time) + (self.num_agents,)
            m = jax.tree.map(lambda x: jnp.broadcast_to(x, shape), m)
            return dataclasses.replace(state, malfunctions=m)
        if (
            dataclasses.is_dataclass(state)
            and not isinstance(state, type)
            and hasattr(state, "env_state")
        ):
            inner = self.set_malfunctions(state.env_state, malfunctions)
            return dataclasses.replace(state, env_state=inner)
        raise UserError(
            f"set_malfunctions got a {type(state).__name__}, which holds no JaxMARLState; "
            "pass the state that reset or step returned"
        )

    def world_state(self, state: JaxMARLState) -> jax.Array:
        """The global state, once: the ``2 n + R`` vector every agent observes."""
        return core.observe(state.world, self.params)

    def _per_agent(self, obs: jax.Array) -> dict[str, jax.Array]:
        return {a: obs for a in self.agents}


def make(env_id: str = "coadapt/GridWorld-v0", **kwargs: Any) -> Any:
    """``jaxmarl.make`` for the grid world, and a stand-in for it.

    One of coadapt's ids (:data:`coadapt.GYM_IDS`: ``coadapt/GridWorld-v0``,
    ``coadapt/GridWorld-Paper-v0``, ``coadapt/GridWorld-Paper-Immobile-v0``) builds a
    :class:`GridWorldJaxMARL` with that id's settings, which ``kwargs`` override. Any other id
    goes to ``jaxmarl.make`` with ``kwargs``, so a JaxMARL baseline that imports this ``make``
    in place of ``jaxmarl.make`` still builds every env it built before.
    """
    if env_id in coadapt.GYM_IDS:
        return GridWorldJaxMARL(**{**coadapt.GYM_IDS[env_id], **kwargs})
    ours = ", ".join(coadapt.GYM_IDS)
    if not HAVE_JAXMARL:
        raise UserError(
            f"unknown env id {env_id!r}: coadapt's are {ours}; other ids go to jaxmarl.make, "
            "and jaxmarl is not installed (pip install 'coadapt[jaxmarl]')"
        )
    import jaxmarl

    if env_id not in jaxmarl.registered_envs:
        raise UserError(
            f"unknown env id {env_id!r}: coadapt's are {ours}, JaxMARL's are listed in "
            "jaxmarl.registered_envs"
        )
    return jaxmarl.make(env_id, **kwargs)
