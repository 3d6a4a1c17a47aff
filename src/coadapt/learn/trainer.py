"""The one trainer: Algorithm 1 of the paper for IQL, VDN, QMIX and their CA- variants.

Read top to bottom: ``rollout`` (acting, epsilon-greedy), ``td_loss`` (eq. 1 with the team
reward of eq. 2), ``act`` and ``episode`` (one pass of Algorithm 1's outer loop plus the greedy
test, the malfunction schedule and the trigger); :func:`coadapt.learn.chunk.run_chunk` runs
them (a ``lax.scan`` over episodes, ``vmap``-ed over seeds; on a CPU the seeds act one after
another, see :func:`coadapt.learn.chunk.act_batch`). Algorithms differ only by mixer and
relational network.

Each part of an episode runs in a named scope (``acting``, ``replay_add``, ``update`` with
``replay_sample``, ``td_loss`` and ``adam``, ``target_sync``, ``greedy_test``): XLA's op
metadata carries them, so a profile (``benchmarks/profile_ops.py``) attributes every op.

Everything is a pure function of ``(config, seed)``: the key of episode ``e`` is
``fold_in(seed_key, e)``, so splitting the scan into chunks never changes a result.

The compiled chunk program, and ``run_chunk`` that runs it, live in :mod:`coadapt.learn.chunk`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from pydantic import ConfigDict, TypeAdapter, ValidationError

from coadapt import relations
from coadapt.adapt.trigger import MalfunctionTrigger, TriggerConfig, TriggerState
from coadapt.env import core, rules
from coadapt.env import rollout as env_rollout
from coadapt.env.malfunctions import Schedule
from coadapt.errors import UserError
from coadapt.learn.algorithms import algorithm_parts
from coadapt.learn.mixers import Mixer
from coadapt.learn.networks import AgentNetworks
from coadapt.learn.replay import (
    EpisodeReplay,
    Replay,
    episode_replay_add,
    episode_replay_init,
    episode_replay_sample,
    replay_add,
    replay_init,
    replay_sample,
)
from coadapt.learn.sections import (
    ChunkEpisodes,
    EvaluationConfig,
    ExplorationConfig,
    LearningConfig,
    MixerConfig,
    NetworkConfig,
    RelationsConfig,
)
from coadapt.numerics import clip_by_global_norm, fixed_order_mean, fixed_order_sum
from coadapt.sections import format_error

_CHUNK_EPISODES = TypeAdapter(ChunkEpisodes, config=ConfigDict(strict=True))


@struct.dataclass
class TrainState:
    """Everything one seed carries from episode to episode (and what a checkpoint holds)."""

    params: Any
    target_params: Any
    opt_state: Any
    replay: Replay | EpisodeReplay
    eps_anchor: jax.Array  # () int32: episode at which the epsilon schedule last (re)started
    steps_since_anchor: jax.Array  # () int32: environment steps since then
    episodes_at_floor: jax.Array  # () int32: episodes since then with epsilon at its floor
    supported: jax.Array  # (n,) bool: agents the CA relational network currently supports
    weights: jax.Array  # (n, n) float32: the relational network in force
    trigger: TriggerState
    key: jax.Array  # the seed's base key


@struct.dataclass
class Scenario:
    """The data of a run that are arguments of the compiled chunk, not constants in it."""

    env_params: core.EnvParams
    base_weights: jax.Array  # (n, n) float32
    schedule: Schedule
    ca: jax.Array  # () bool: collaborative adaptation on (the CA- variants)


@dataclass(frozen=True)
class TrainerSpec:
    """Static description of one algorithm on one scenario: its shapes, and its
    hyperparameters as the experiment config's sections, under the config's names
    (``spec.learning.lr`` is ``learning.lr``)."""

    algorithm: str
    n_agents: int
    obs_dim: int
    max_steps: int
    network: NetworkConfig
    mixer: MixerConfig
    learning: LearningConfig
    exploration: ExplorationConfig
    trigger: TriggerConfig
    relations: RelationsConfig
    evaluation: EvaluationConfig

    @property
    def mixer_kind(self) -> str:
        """The algorithm's mixer: ``none`` (IQL), ``sum`` (VDN) or ``qmix``."""
        return algorithm_parts(self.algorithm)[0]


class Trainer:
    """Builds the pure functions of Algorithm 1 for one algorithm and one scenario.

    Config-free: ``spec`` holds the hyperparameters (named as the config keys are), and
    ``scenario`` the environment, the base relational network, the malfunction schedule and
    whether CA is on, as data. ``coadapt.config.bridge.make_trainer`` builds one from an
    experiment config.
    """

    def __init__(self, spec: TrainerSpec, scenario: Scenario, chunk_length: int = 500):
        self.spec = s = spec
        #: The data of the run (the arguments of the compiled chunk, traced inside it).
        self.scenario = scenario
        self.env_params = scenario.env_params
        #: Whether the relational network switches to support on a firing: data, so a base
        #: algorithm and its CA- variant share one compiled chunk.
        self.ca = scenario.ca
        self.networks = AgentNetworks(
            s.n_agents, s.obs_dim, rules.N_ACTIONS, s.network.hidden, s.network.share_parameters
        )
        self.mixer = Mixer(
            s.mixer_kind, s.n_agents, s.obs_dim, s.mixer.embed_dim, s.mixer.hypernet_hidden
        )
        self.optimizer = optax.adam(s.learning.lr, eps=s.learning.adam_eps)
        if s.learning.grad_clip_norm is not None:
            self.optimizer = optax.chain(
                clip_by_global_norm(s.learning.grad_clip_norm), self.optimizer
            )
        self.trigger = MalfunctionTrigger.of(s.trigger)
        self.base_weights = scenario.base_weights
        self.schedule = scenario.schedule
        try:  # the one check of a chunk's length, the config's (run.chunk_episodes)
            _CHUNK_EPISODES.validate_python(chunk_length)
        except ValidationError as exc:
            raise UserError(format_error(exc, "chunk_length")) from None
        self.chunk_length = chunk_length

    # ----- state -------------------------------------------------------------------------
    def init(self, seed: int) -> TrainState:
        k_init, key = jax.random.split(jax.random.PRNGKey(seed))
        k_net, k_mix = jax.random.split(k_init)
        params = {"agents": self.networks.init(k_net), "mixer": self.mixer.init(k_mix)}
        s = self.spec
        return TrainState(
            params=params,
            target_params=params,
            opt_state=self.optimizer.init(params),
            replay=self._replay_init(),
            eps_anchor=jnp.int32(0),
            steps_since_anchor=jnp.int32(0),
            episodes_at_floor=jnp.int32(0),
            supported=jnp.zeros(s.n_agents, bool),
            weights=self.base_weights,
            trigger=self.trigger.init(s.n_agents),
            key=key,
        )

    def _replay_init(self) -> Replay | EpisodeReplay:
        s = self.spec
        if s.learning.sample_unit == "episode":
            # The same step budget, as padded episodes (as EPyMARL's buffer is padded).
            episodes = max(s.learning.buffer_size // s.max_steps, 1)
            return episode_replay_init(episodes, s.max_steps, s.obs_dim, s.n_agents)
        return replay_init(s.learning.buffer_size, s.obs_dim, s.n_agents)

    def init_batch(self, seeds: list[int]) -> TrainState:
        states = [self.init(seed) for seed in seeds]
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)

    def decay_fraction(self, state: TrainState, episode: jax.Array) -> jax.Array:
        """How far the epsilon schedule has run since its last (re)start, in ``[0, 1]``: over
        ``decay_episodes`` episodes, or (``exploration.unit = "steps"``, EPyMARL's unit)
        over ``decay_steps`` environment steps."""
        s = self.spec
        if s.exploration.unit == "steps":
            return jnp.clip(state.steps_since_anchor / s.exploration.decay_steps, 0.0, 1.0)
        return jnp.clip((episode - state.eps_anchor) / s.exploration.decay_episodes, 0.0, 1.0)

    def epsilon(self, state: TrainState, episode: jax.Array) -> jax.Array:
        """Linear decay from ``eps_start`` to ``eps_end``; the paper's "reset" restarts it."""
        s = self.spec
        return s.exploration.eps_start + (
            s.exploration.eps_end - s.exploration.eps_start
        ) * self.decay_fraction(state, episode)

    # ----- acting ------------------------------------------------------------------------
    def rollout(
        self, params: Any, env_params: core.EnvParams, key: jax.Array, eps: jax.Array
    ) -> tuple[dict[str, jax.Array], jax.Array, jax.Array]:
        """One episode, epsilon-greedy per agent. Returns (transitions, valid mask, returns).

        The one rollout (:func:`coadapt.env.rollout.rollout`): ``max_steps`` rows, the steps
        after the episode ended masked (under ``vmap`` over seeds, acting stops when every
        seed's episode has ended). The chunk's training rollouts go through
        :func:`coadapt.learn.chunk.act_batch`, seed by seed on a CPU.
        """
        s = self.spec
        policy = self.networks.epsilon_greedy(params["agents"], eps)
        trajectory = env_rollout.rollout(key, env_params, policy, s.max_steps)
        # With ``truncation = "terminal"`` a timeout stops bootstrapping too (EPyMARL's
        # convention when the env gives no ``episode_limit``).
        stops = trajectory.terminated | (
            trajectory.truncated & (s.learning.truncation == "terminal")
        )
        transitions = {
            "obs": trajectory.obs,
            "actions": trajectory.actions,
            "rewards": trajectory.rewards,
            "next_obs": trajectory.next_obs,
            "terminated": stops,
        }
        return transitions, trajectory.valid, trajectory.returns()

    # ----- learning ----------------------------------------------------------------------
    def td_loss(
        self, params: Any, target_params: Any, batch: dict, weights: jax.Array
    ) -> jax.Array:
        """Squared TD error (paper eq. 1) with ``r_team`` from the relational network (eq. 2).

        IQL (mixer ``none``) trains each agent on ``sum_j w_ij r_j``; VDN and QMIX train
        ``Q_total`` on ``r_team = sum_i sum_j w_ij r_j``. Termination stops bootstrapping.
        The batch may have any leading shape (``(b,)`` transitions or ``(b, T)`` episode
        steps); with a ``valid`` mask the mean runs over the valid steps only.
        """
        s = self.spec
        q = self.networks.apply(params["agents"], batch["obs"])  # (..., n, A)
        q_taken = jnp.take_along_axis(q, batch["actions"][..., None], axis=-1)[..., 0]
        q_next_target = self.networks.apply(target_params["agents"], batch["next_obs"])
        if s.learning.double_q:
            a_star = jnp.argmax(self.networks.apply(params["agents"], batch["next_obs"]), axis=-1)
            q_next = jnp.take_along_axis(q_next_target, a_star[..., None], axis=-1)[..., 0]
        else:
            q_next = q_next_target.max(axis=-1)  # (..., n)
        keep = s.learning.gamma * (1.0 - batch["terminated"].astype(jnp.float32))
        if self.mixer.per_agent:
            reward = relations.relational_rewards(weights, batch["rewards"])  # (..., n)
            target = reward + keep[..., None] * q_next
            error = q_taken - jax.lax.stop_gradient(target)
            per_row = fixed_order_sum(self._penalty(error), axis=-1)
        else:
            reward = relations.team_reward(weights, batch["rewards"])  # (...)
            q_total = self.mixer.apply(params["mixer"], q_taken, batch["obs"])
            q_total_next = self.mixer.apply(target_params["mixer"], q_next, batch["next_obs"])
            target = reward + keep * q_total_next
            per_row = self._penalty(q_total - jax.lax.stop_gradient(target))
        if "valid" not in batch:
            return fixed_order_mean(per_row.reshape(-1))
        mask = batch["valid"].astype(jnp.float32)
        return fixed_order_sum((per_row * mask).reshape(-1)) / jnp.maximum(mask.sum(), 1.0)

    def _penalty(self, error: jax.Array) -> jax.Array:
        """The paper's squared TD error, or (``loss = "huber"``) twice the Huber loss, which
        equals the squared error for ``|error| <= delta`` and grows linearly beyond it."""
        if self.spec.learning.loss == "huber":
            return 2.0 * optax.huber_loss(error, delta=self.spec.learning.huber_delta)
        return error**2

    def update(self, state: TrainState, key: jax.Array) -> tuple[TrainState, jax.Array]:
        """``m`` gradient steps on batches of ``b`` (Algorithm 1, inner ``for``)."""
        s = self.spec

        def one_update(carry: tuple, k: jax.Array) -> tuple:
            params, opt_state = carry
            with jax.named_scope("replay_sample"):
                if isinstance(state.replay, EpisodeReplay):
                    batch = episode_replay_sample(state.replay, k, s.learning.batch_size)
                else:
                    batch = replay_sample(state.replay, k, s.learning.batch_size)
            with jax.named_scope("td_loss"):
                loss, grads = jax.value_and_grad(self.td_loss)(
                    params, state.target_params, batch, state.weights
                )
            with jax.named_scope("adam"):
                updates, opt_state = self.optimizer.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), loss

        carry, losses_out = jax.lax.scan(  # type: ignore[var-annotated]
            one_update,
            (state.params, state.opt_state),
            jax.random.split(key, s.learning.updates_per_episode),
        )
        params, opt_state = carry
        losses: jax.Array = losses_out
        mean_loss = fixed_order_mean(losses) if s.learning.updates_per_episode else jnp.float32(0.0)
        return dataclasses.replace(state, params=params, opt_state=opt_state), mean_loss

    # ----- one episode of Algorithm 1 ----------------------------------------------------
    def _episode_setup(self, key: jax.Array, episode: jax.Array) -> tuple:
        k_roll, k_update, k_test = jax.random.split(jax.random.fold_in(key, episode), 3)
        env_params = self.env_params.with_malfunctions(
            self.schedule.malfunctions_at(episode, self.spec.n_agents)
        )
        return (k_roll, k_update, k_test), env_params

    def act(self, params: Any, key: jax.Array, eps: jax.Array, episode: jax.Array) -> tuple:
        """Episode ``episode``'s epsilon-greedy rollout of one seed (``key``: its base key),
        the first step of :meth:`episode`."""
        (k_roll, _, _), env_params = self._episode_setup(key, episode)
        with jax.named_scope("acting"):  # the scopes: see the module docstring
            return self.rollout(params, env_params, k_roll, eps)

    def episode(
        self, state: TrainState, episode: jax.Array, acted: tuple | None = None
    ) -> tuple[TrainState, dict]:
        """One pass of Algorithm 1's outer loop for one seed, plus the target sync, the greedy
        test and the trigger; ``acted`` is :meth:`act`'s result (the chunk's), else acted here."""
        s = self.spec
        (_, k_update, k_test), env_params = self._episode_setup(state.key, episode)
        decayed = self.decay_fraction(state, episode) >= 1.0
        eps = self.epsilon(state, episode)
        if acted is None:
            acted = self.act(state.params, state.key, eps, episode)
        transitions, valid, returns = acted
        replay: Replay | EpisodeReplay
        with jax.named_scope("replay_add"):
            if isinstance(state.replay, EpisodeReplay):
                replay = episode_replay_add(state.replay, transitions, valid)
            else:
                replay = replay_add(state.replay, transitions, valid)
        state = dataclasses.replace(state, replay=replay)
        with jax.named_scope("update"):
            state, loss = self.update(state, k_update)

        with jax.named_scope("target_sync"):
            if s.learning.target_tau > 0.0:
                # Polyak averaging after every episode, in place of the paper's hard copy.
                target = optax.incremental_update(
                    state.params, state.target_params, s.learning.target_tau
                )
            else:
                # ``episode`` is not batched over seeds: a real branch, so the other episodes
                # neither read nor write the parameters here.
                sync = (episode + 1) % s.learning.target_update_every == 0
                target = jax.lax.cond(sync, lambda: state.params, lambda: state.target_params)
        state = dataclasses.replace(state, target_params=target)

        # The greedy test every ``test_every`` episodes; ``episode`` is not batched over seeds,
        # so this stays a real branch under vmap and costs nothing on other episodes.
        is_test = episode % s.evaluation.test_every == 0
        with jax.named_scope("greedy_test"):
            test_returns = jax.lax.cond(
                is_test,
                lambda: self.rollout(state.params, env_params, k_test, jnp.float32(0.0))[2],
                lambda: jnp.full((s.n_agents,), jnp.nan, jnp.float32),
            )

        # The malfunction trigger watches only the agents' training rewards.
        # Armed once exploration has decayed and the team has had time to settle (the paper's
        # assumption: malfunctions strike after convergence): ``settle_episodes`` episodes
        # after epsilon reached its floor, whichever unit the schedule counts in.
        at_floor = state.episodes_at_floor + decayed.astype(jnp.int32)
        armed = at_floor > s.trigger.settle_episodes
        oracle_fire, oracle_agents = self.schedule.fires_at(episode, s.n_agents)
        # Supporters: agents with a support edge toward an agent acted on (support_matrix
        # gives every other agent one); a base learner's network gains no edges.
        count = state.supported.astype(jnp.int32)  # integer sums are exact in any order
        supporters = self.ca & (count.sum() - count > 0)
        trigger, firing = self.trigger.update(
            state.trigger,
            returns,
            episode,
            armed,
            oracle_fire,
            oracle_agents,
            supported=state.supported,
            supporters=supporters,
        )
        weights_used = state.weights
        supported = state.supported | firing.acted
        # CA (Fig. 1c): edges toward the detected agents, kept on top of the base network;
        # ``self.ca`` is data, so a base algorithm and its CA- variant share one program.
        support = relations.support_matrix(supported, s.relations.support_weight)
        adapted = jnp.maximum(support, self.base_weights)
        if s.relations.keep_total_weight:
            # A positive rescaling ranks every joint policy as before, and keeps the TD
            # errors (so Adam's steps) at the base network's scale (docs/stability.md).
            scale = self.base_weights.sum() / fixed_order_sum(adapted.reshape(-1))
            adapted = adapted * jnp.where(supported.any(), scale, 1.0)
        weights = jnp.where(self.ca, adapted, state.weights)
        acts = firing.acts
        state = dataclasses.replace(
            state,
            trigger=trigger,
            eps_anchor=jnp.where(acts, episode + 1, state.eps_anchor).astype(jnp.int32),
            steps_since_anchor=jnp.where(
                acts, 0, state.steps_since_anchor + valid.sum().astype(jnp.int32)
            ).astype(jnp.int32),
            episodes_at_floor=jnp.where(acts, 0, at_floor).astype(jnp.int32),
            supported=supported,
            weights=weights.astype(jnp.float32),
        )
        metrics = {
            "train_reward": returns,
            "test_reward": test_returns,
            "epsilon": eps,
            "episode_length": valid.sum().astype(jnp.int32),
            "team_reward": fixed_order_sum(returns),
            "relational_team_reward": relations.team_reward(weights_used, returns),
            "loss": loss,
            "malfunctioning": env_params.malfunctions.kind != rules.HEALTHY,
            "trigger_fired": firing.fired,
            "trigger_named": firing.named,
            "trigger_acted": firing.acted,
            "trigger_drop": firing.drop,
            "relation_weights": weights_used,
        }
        return state, metrics
