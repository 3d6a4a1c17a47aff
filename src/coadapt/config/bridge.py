"""The bridges from a config to the layers below it: the config-free trainer
(:func:`make_trainer`, the one translation of a config into a ``TrainerSpec``) and the host-side
malfunction schedule (:func:`host_schedule`, whose meaning lives in
:class:`coadapt.env.malfunctions.HostSchedule`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from coadapt import relations
from coadapt.adapt.trigger import MalfunctionTrigger
from coadapt.config.model import ExperimentConfig
from coadapt.env import core
from coadapt.env.layouts import get_layout
from coadapt.env.malfunctions import HostSchedule, schedule_from
from coadapt.learn.algorithms import algorithm_parts
from coadapt.learn.trainer import Scenario, Trainer, TrainerSpec


def state_template(config: ExperimentConfig, algorithm: str, seeds: list[int]) -> tuple:
    """``(trainer, jax.eval_shape of its state for seeds)``: what a checkpoint must match."""
    trainer = make_trainer(config, algorithm)
    return trainer, jax.eval_shape(lambda: trainer.init_batch(seeds))


def make_trainer(config: ExperimentConfig, algorithm: str) -> Trainer:
    """The one bridge from a config to the config-free ``coadapt.learn.trainer.Trainer``."""
    mixer, ca = algorithm_parts(algorithm)
    env = config.env
    params = core.make_params(
        env.layout, env.max_steps, None, env.resource_reward, env.step_penalty
    )
    learning, exploration, t = config.learning, config.exploration, config.trigger
    spec = TrainerSpec(
        algorithm=algorithm,
        mixer=mixer,
        ca=ca,
        n_agents=params.n_agents,
        obs_dim=params.obs_dim,
        max_steps=params.max_steps,
        hidden=tuple(config.network.hidden),
        share_parameters=config.network.share_parameters,
        embed_dim=config.mixer.embed_dim,
        hypernet_hidden=config.mixer.hypernet_hidden,
        lr=learning.lr,
        adam_eps=learning.adam_eps,
        gamma=learning.gamma,
        batch_size=learning.batch_size,
        updates=learning.updates_per_episode,
        buffer_size=learning.buffer_size,
        target_every=learning.target_update_every,
        double_q=learning.double_q,
        loss=learning.loss,
        huber_delta=learning.huber_delta,
        grad_clip_norm=learning.grad_clip_norm,
        target_tau=learning.target_tau,
        truncation=learning.truncation,
        sample_unit=learning.sample_unit,
        eps_start=exploration.eps_start,
        eps_end=exploration.eps_end,
        eps_decay=exploration.decay_episodes,
        eps_unit=exploration.unit,
        eps_decay_steps=exploration.decay_steps,
        test_every=config.evaluation.test_every,
        support_weight=config.relations.support_weight,
        keep_total_weight=config.relations.keep_total_weight,
        settle_episodes=t.settle_episodes,
        trigger=MalfunctionTrigger(
            mode=t.mode,
            window=t.window,
            reference_window=t.reference_window,
            threshold=t.threshold,
            z=t.z,
            name_fraction=t.name_fraction,
            rearm=t.rearm,
            converge_delta=t.converge_delta,
            converge_lambda=t.converge_lambda,
        ),
    )
    before = config.relations.before
    if isinstance(before, str):
        network = relations.parse_relations(before, params.n_agents)
    else:
        network = relations.RelationalNetwork.from_edges(params.n_agents, before)
    schedule = schedule_from(
        [(m.agent, m.type, m.episode) for m in config.malfunctions], params.n_agents
    )
    scenario = Scenario(
        env_params=params,
        base_weights=jnp.asarray(network.weights, jnp.float32),
        schedule=schedule,
        ca=jnp.asarray(ca, bool),
    )
    return Trainer(spec, scenario, config.run.chunk_episodes)


def host_schedule(config: ExperimentConfig) -> HostSchedule:
    """The config's ``[[malfunctions]]`` over its training episodes, read on the host."""
    n_agents = get_layout(config.env.layout).n_agents
    return HostSchedule.of(config.malfunctions, n_agents, config.episodes)
