"""The compiled chunk: episodes ``start .. start + count - 1`` of a batch of seeds, one program,
and :func:`run_chunk`, which runs it for any number of episodes.

A ``lax.scan`` over episodes of :meth:`coadapt.learn.trainer.Trainer.episode`, ``vmap``-ed
over seeds, but for training's acting (:func:`act_batch`: on a CPU the seeds act one after
another; the greedy test, inside the episode, acts as one batch).

Compiled once: the chunk program has one fixed length (``chunk_length``) and takes the number
of episodes to run as data (the tail is skipped by ``lax.cond``), and it takes the scenario
(environment, base relational network, malfunction schedule, CA on or off) as arguments, so
every chunk of every run of one shape (and a base algorithm and its CA- variant) shares one
compiled program per process (and, with JAX's persistent cache, across processes).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.learn.trainer import Scenario, Trainer, TrainerSpec, TrainState


def _program_spec(spec: TrainerSpec) -> TrainerSpec:
    """What the compiled program depends on: the spec without what the program takes as data
    (see :class:`Scenario`): whether CA is on (a CA- algorithm compiles as its base) and the
    base relational network (``relations.before``)."""
    return dataclasses.replace(
        spec,
        algorithm=spec.algorithm.lower().removeprefix("ca-"),
        relations=spec.relations.model_copy(update={"before": "self"}),
    )


#: How :func:`act_batch` orders the seeds' rollouts.
ACTING_ORDERS = ("platform", "seed_by_seed", "batched")


def act_batch(
    trainer: Trainer, batch_state: TrainState, episode: jax.Array, order: str = "platform"
) -> tuple:
    """Every seed's :meth:`Trainer.act` for ``episode`` (leading axis: seed).

    ``seed_by_seed``: one after another, each stopping at its own episode's end with its
    networks in cache; ``batched``: as one batch, until every seed's episode has ended;
    ``platform`` (the chunk's): seed by seed on a CPU, batched elsewhere (a GPU), where
    batching is what pays (README, "Performance"). All give the same rows (tested).
    """
    if order not in ACTING_ORDERS:
        raise ValueError(f"unknown acting order {order!r}; use one of {ACTING_ORDERS}")
    eps = jax.vmap(trainer.epsilon, in_axes=(0, None))(batch_state, episode)
    # Only what acting reads goes into the per-seed loop (not the replay memory).
    seeds = (batch_state.params, batch_state.key, eps)

    def seed_by_seed(seeds: tuple, e: jax.Array) -> tuple:
        return jax.lax.map(lambda one: trainer.act(one[0], one[1], one[2], e), seeds)

    def batched(seeds: tuple, e: jax.Array) -> tuple:
        params, keys, eps = seeds
        return jax.vmap(trainer.act, in_axes=(0, 0, 0, None))(params, keys, eps, e)

    if order == "seed_by_seed":
        return seed_by_seed(seeds, episode)
    if order == "batched":
        return batched(seeds, episode)
    return jax.lax.platform_dependent(seeds, episode, cpu=seed_by_seed, default=batched)


def chunk_program(spec: TrainerSpec, length: int) -> Any:
    """The jitted chunk for ``spec`` and a chunk length, shared by every trainer whose spec
    differs only by the CA switch and the base relational network."""
    return _compiled_chunk(_program_spec(spec), length)


@functools.cache
def _compiled_chunk(spec: TrainerSpec, length: int) -> Any:

    def chunk(
        state: TrainState, start: jax.Array, count: jax.Array, scenario: Scenario
    ) -> tuple[TrainState, dict]:
        trainer = Trainer(spec, scenario, length)
        learn = jax.vmap(trainer.episode, in_axes=(0, None, 0))

        def run_episode(batch_state: TrainState, episode: jax.Array) -> tuple:
            return learn(batch_state, episode, act_batch(trainer, batch_state, episode))

        def body(batch_state: TrainState, i: jax.Array) -> tuple:
            episode = start + i
            shapes = jax.eval_shape(run_episode, batch_state, episode)[1]

            def skip(st: TrainState, _: jax.Array) -> tuple:
                # Past ``count``: nothing runs (a real branch: ``i`` is not batched).
                return st, jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)

            return jax.lax.cond(i < count, run_episode, skip, batch_state, episode)

        return jax.lax.scan(body, state, jnp.arange(length, dtype=jnp.int32))

    return jax.jit(chunk, donate_argnums=(0,))


def run_chunk(
    trainer: Trainer, state: TrainState, start: int, length: int
) -> tuple[TrainState, dict]:
    """Episodes ``start .. start+length-1`` of ``trainer`` for a batch of seeds. Metrics:
    (length, seeds, ...) host arrays.

    Runs the one compiled chunk program (``chunk_length`` episodes, the tail skipped) as
    often as ``length`` needs. ``state`` is donated: do not reuse the argument after it.
    """
    program = chunk_program(trainer.spec, trainer.chunk_length)
    scenario = trainer.scenario
    parts: list[dict] = []
    done = 0
    while done < length or not parts:
        count = min(trainer.chunk_length, length - done)
        state, metrics = program(state, jnp.int32(start + done), jnp.int32(count), scenario)
        # Cut on the host: a device slice would compile once per distinct length.
        parts.append(jax.tree_util.tree_map(lambda x, c=count: np.asarray(x)[:c], metrics))
        done += count
    if len(parts) == 1:
        return state, parts[0]
    return state, jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)


def chunk_hlo(trainer: Trainer, state: TrainState) -> str:
    """The optimised HLO of ``trainer``'s compiled chunk program for ``state``'s batch of
    seeds: what a profile's op names refer to (``benchmarks/profile_ops.py``)."""
    program = chunk_program(trainer.spec, trainer.chunk_length)
    lowered = program.lower(state, jnp.int32(0), jnp.int32(1), trainer.scenario)
    return str(lowered.compile().as_text())
