"""Greedy replays of a run's policies: ``coadapt evaluate`` (evaluation.csv) and ``render`` (a GIF).

Evaluation episode ``i`` of seed ``s`` has the key ``fold_in(fold_in(K, s), i)``, the same for
every algorithm; the rendered episode of a seed is its evaluation episode 0.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from coadapt.agents import agent_index, agent_label
from coadapt.config.bridge import host_schedule, make_trainer
from coadapt.config.model import ExperimentConfig
from coadapt.defaults import EVALUATION_EPISODES, GIF_FPS, MAX_EVALUATION_EPISODES
from coadapt.env import render
from coadapt.env.malfunctions import describe, is_stochastic
from coadapt.env.rollout import episode_states, rollout
from coadapt.errors import UserError
from coadapt.evaluation.policies import Policy, load_policies, read_policy_file
from coadapt.io import atomic_write_text, write_gif
from coadapt.report.stats import mean_ci
from coadapt.store.checkpoints import config_fingerprint
from coadapt.store.provenance import read_run_config

#: Base of the keys of evaluation episodes (distinct from every training key).
_EVALUATION_KEY = 2**20


def _evaluation_env(config: ExperimentConfig, algorithm: str, episodes_done: int) -> Any:
    """The trainer and the environment as it is at the last episode the policy trained."""
    trainer = make_trainer(config, algorithm)
    n = trainer.spec.n_agents
    episode = jnp.int32(max(0, episodes_done - 1))
    env_params = trainer.env_params.with_malfunctions(trainer.schedule.malfunctions_at(episode, n))
    return trainer, env_params


#: One jitted greedy evaluator per config (fingerprint): see :func:`_greedy_episodes`.
_EVALUATORS: dict[str, Any] = {}


def _greedy_episodes(config: ExperimentConfig, algorithm: str) -> Any:
    """A jitted ``(params (S, ...), env_params, keys (S, E)) -> Trajectory (S, E, ...)`` of
    greedy episodes: the one rollout (:func:`coadapt.env.rollout.rollout`) of the trainer's
    own policy at ``eps = 0``, as in its greedy test. The acting networks are the same for
    every algorithm of a config (algorithms differ in mixer and relational network only), so
    one compilation serves them all, and ``evaluate`` and ``render`` share it."""
    key = config_fingerprint(config)
    if key not in _EVALUATORS:
        trainer = make_trainer(config, algorithm)

        def episode(params: Any, env_params: Any, episode_key: jax.Array) -> Any:
            policy = trainer.networks.epsilon_greedy(params["agents"], 0.0)
            return rollout(episode_key, env_params, policy, trainer.spec.max_steps)

        over_episodes = jax.vmap(episode, in_axes=(None, None, 0))
        _EVALUATORS[key] = jax.jit(jax.vmap(over_episodes, in_axes=(0, None, 0)))
    return _EVALUATORS[key]


def _episode_keys(seeds: Sequence[int], episodes: int) -> Any:
    """``(seeds, episodes)`` keys ``fold_in(fold_in(K, seed), i)``."""
    base = jax.random.PRNGKey(_EVALUATION_KEY)

    def key(seed: jax.Array, i: jax.Array) -> jax.Array:
        return jax.random.fold_in(jax.random.fold_in(base, seed), i)

    over_episodes = jax.vmap(key, in_axes=(None, 0))
    return jax.vmap(over_episodes, in_axes=(0, None))(
        jax.numpy.asarray(list(seeds)), jax.numpy.arange(episodes)
    )


def _check_episodes(episodes: int) -> None:
    if not 1 <= episodes <= MAX_EVALUATION_EPISODES:
        raise UserError(
            f"--episodes must be between 1 and {MAX_EVALUATION_EPISODES:,} (one batch in "
            f"memory), got {episodes}"
        )


def evaluate_policies(
    config: ExperimentConfig, policies: Sequence[Policy], episodes: int
) -> dict[tuple[str, int], np.ndarray]:
    """``{(algorithm, seed): returns (episodes, agents)}`` of greedy episodes under the
    malfunctions in force at each policy's last trained episode. The key of episode ``i`` of
    ``seed`` is ``fold_in(fold_in(K, seed), i)``: the same for every algorithm."""

    _check_episodes(episodes)
    out: dict[tuple[str, int], np.ndarray] = {}
    for policy in policies:
        _, env_params = _evaluation_env(config, policy.algorithm, policy.episodes_done)
        batched = _greedy_episodes(config, policy.algorithm)
        keys = _episode_keys(policy.seeds, episodes)
        trajectories = batched(policy.params, env_params, keys)
        values = np.asarray(trajectories.returns(), dtype=np.float64)
        for k, seed in enumerate(policy.seeds):
            out[(policy.algorithm, seed)] = values[k]
    return out


def evaluate_run(
    out_dir: str | os.PathLike[str],
    episodes: int = EVALUATION_EPISODES,
    checkpoint: str | os.PathLike[str] | None = None,
) -> pd.DataFrame:
    """Greedy re-evaluation of a run's final (or one given) checkpoint; writes evaluation.csv.

    Per algorithm and agent (and ``team``): the mean over seeds of each seed's mean return over
    ``episodes`` greedy episodes, with a Student-t 95% CI over seeds. Columns: ``algorithm,
    agent, mean, ci95_low, ci95_high, n, episodes, checkpoint_episode, malfunctions,
    deterministic``. Without an ``erratic`` malfunction the greedy episodes are deterministic:
    every episode of a seed is the same, and the interval is the spread across seeds.
    """
    _check_episodes(episodes)  # before any checkpoint is read
    out = Path(out_dir)
    config = read_run_config(out)
    if checkpoint is not None:
        single = read_policy_file(Path(checkpoint), config)
        groups = {single.algorithm: [single]}
    else:
        groups = {a: load_policies(out, a, "after", config=config) for a in config.algorithms}
    rows = []
    for algorithm, policies in groups.items():
        returns = evaluate_policies(config, policies, episodes)
        stacked = np.stack([returns[(algorithm, s)] for p in policies for s in p.seeds])
        done = policies[0].episodes_done
        active = host_schedule(config).in_force(max(0, done - 1))
        deterministic = not is_stochastic(active)
        per_seed = stacked.mean(axis=1)  # (seeds, n)
        labels = [agent_label(k) for k in range(stacked.shape[-1])]
        columns = [*labels, "team"]
        values = np.concatenate([per_seed, per_seed.sum(axis=1, keepdims=True)], axis=1)
        for j, label in enumerate(columns):
            interval = mean_ci(values[:, j])
            rows.append(
                {
                    "algorithm": algorithm,
                    "agent": label,
                    "mean": interval.mean,
                    "ci95_low": interval.low,
                    "ci95_high": interval.high,
                    "n": interval.n,
                    "episodes": episodes,
                    "checkpoint_episode": done,
                    "malfunctions": describe(active),
                    "deterministic": deterministic,
                }
            )
    frame = pd.DataFrame(rows)
    atomic_write_text(out / "evaluation.csv", frame.to_csv(index=False))
    return frame


@dataclass
class Rendering:
    """What :func:`render_episode` wrote and saw."""

    path: Path
    frames: int
    returns: dict[str, float]
    malfunctions: str
    #: Per malfunctioning agent: ``moves`` (steps in which it changed cell: pushes, for an
    #: immobile agent) and ``on_resource`` (whether it ends the episode on a resource).
    broken: dict[str, dict[str, Any]]
    episodes_done: int
    recomputed: bool


def render_episode(
    out_dir: str | os.PathLike[str],
    algorithm: str,
    seed: int,
    when: str,
    gif: str | os.PathLike[str] | None = None,
    *,
    force: bool = False,
    fps: int = GIF_FPS,
    log: Callable[[str], None] | None = None,
) -> Rendering:
    """An animated GIF of one greedy episode of ``algorithm``'s policy for ``seed``.

    ``before``: the parameters at the first malfunction episode in the healthy world; ``after``:
    the final parameters under the malfunctions in force at the end of training. An existing
    ``gif`` is refused unless ``force``.
    """
    out = Path(out_dir)
    config = read_run_config(out)
    if seed not in config.seed_list:
        raise UserError(
            f"seed {seed} is not in this run; choose one of "
            f"{config.seed_list[0]}..{config.seed_list[-1]}"
        )
    target = Path(gif) if gif is not None else out / f"{algorithm}-seed{seed}-{when}.gif"
    if target.is_dir():
        raise UserError(f"--gif {str(target)!r} is a folder; give a file name such as run.gif")
    if target.suffix.lower() != ".gif":
        # What is written is a GIF; and so --force can never overwrite a run's own files
        # (config.toml, a checkpoint, the metrics), none of which ends in .gif.
        raise UserError(
            f"--gif {str(target)!r} does not end in .gif; give a file name such as run.gif"
        )
    if os.path.lexists(target) and not force:  # a dangling link is the user's too
        raise UserError(f"{str(target)!r} exists; pass --force to overwrite it or another --gif")
    policies = load_policies(out, algorithm, when, config=config, log=log, seed=seed)
    policy = next((p for p in policies if seed in p.seeds), None)
    if policy is None:
        raise UserError(f"{str(out)!r} has no checkpoint of {algorithm} for seed {seed}")
    _, env_params = _evaluation_env(config, algorithm, policy.episodes_done)
    # Evaluation episode 0 of this seed: the evaluator of evaluate_policies, on the policy's
    # seeds as `evaluate --episodes 1` runs it, so the GIF is that episode by construction.
    episodes = _greedy_episodes(config, algorithm)(
        policy.params, env_params, _episode_keys(policy.seeds, 1)
    )
    index = policy.seeds.index(seed)
    trajectory = jax.tree_util.tree_map(lambda leaf: leaf[index, 0], episodes)
    states = episode_states(trajectory)
    total = np.asarray(trajectory.returns(), dtype=np.float64)
    taken = len(states) - 1
    on_resource = np.asarray(trajectory.on_resource[taken - 1], bool)
    positions = np.stack([np.asarray(s.positions) for s in states])
    moves = np.any(positions[1:] != positions[:-1], axis=-1).sum(axis=0)
    frames = [render.render_rgb(env_params, s) for s in states]
    write_gif(frames, target, fps=fps)
    active = host_schedule(config).in_force(max(0, policy.episodes_done - 1))

    n = env_params.n_agents
    return Rendering(
        path=target,
        frames=len(frames),
        returns={agent_label(k): float(total[k]) for k in range(n)},
        malfunctions=describe(active),
        broken={
            a: {
                "moves": int(moves[agent_index(a, n)]),
                "on_resource": bool(on_resource[agent_index(a, n)]),
            }
            for a in active
        },
        episodes_done=policy.episodes_done,
        recomputed=policy.recomputed,
    )
