"""The bridges from a config to the layers below it: the config-free trainer
(:func:`make_trainer`, the one translation of a config into a ``TrainerSpec``) and the host-side
malfunction schedule (:func:`host_schedule`, whose meaning lives in
:class:`coadapt.env.malfunctions.HostSchedule`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from coadapt import relations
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
    """The one bridge from a config to the config-free ``coadapt.learn.trainer.Trainer``: its
    spec holds the config's own sections."""
    _, ca = algorithm_parts(algorithm)
    env = config.env
    params = core.make_params(
        env.layout, env.max_steps, None, env.resource_reward, env.step_penalty
    )
    spec = TrainerSpec(
        algorithm=algorithm,
        n_agents=params.n_agents,
        obs_dim=params.obs_dim,
        max_steps=params.max_steps,
        network=config.network,
        mixer=config.mixer,
        learning=config.learning,
        exploration=config.exploration,
        trigger=config.trigger,
        relations=config.relations,
        evaluation=config.evaluation,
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
