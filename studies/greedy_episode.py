"""The states where a trained policy fails: one greedy episode, step by step, with Q-values.

    python studies/greedy_episode.py RUN_DIR [--algorithm ca-vdn] [--seed 1]

Replays evaluation episode 0 of the final policy (the episode ``coadapt render`` draws), in the
world at the end of training, and prints for each step the grid, every agent's reward and
greedy action, and Q_total of the greedy joint action (through the run's mixer). At the first
state the episode returns to (the greedy policy then cycles, as the environment and the policy
are deterministic), it prints every agent's Q-value per action, and Q_total for each action of
each agent with the others greedy: whether the joint action that ends the episode is valued
below the one that goes on (docs/adaptation.md, "Where CA helps").
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from coadapt.agents import agent_label  # noqa: E402
from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.env import core, render  # noqa: E402
from coadapt.env.rollout import episode_states  # noqa: E402
from coadapt.env.rules import ACTION_NAMES  # noqa: E402
from coadapt.evaluation.evaluate import (  # noqa: E402
    _episode_keys,
    _evaluation_env,
    _greedy_episodes,
)
from coadapt.evaluation.policies import load_policies  # noqa: E402
from coadapt.store.provenance import read_run_config  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--algorithm", default="ca-vdn")
    ap.add_argument("--seed", type=int, default=None)
    opts = ap.parse_args()
    config = read_run_config(opts.run_dir)
    seed = config.seed_list[0] if opts.seed is None else opts.seed
    policy = next(
        p
        for p in load_policies(opts.run_dir, opts.algorithm, "after", config=config, seed=seed)
        if seed in p.seeds
    )
    _, env_params = _evaluation_env(config, opts.algorithm, policy.episodes_done)
    episodes = _greedy_episodes(config, opts.algorithm)(
        policy.params, env_params, _episode_keys(policy.seeds, 1)
    )
    index = policy.seeds.index(seed)
    trajectory = jax.tree_util.tree_map(lambda leaf: leaf[index, 0], episodes)
    params = jax.tree_util.tree_map(lambda leaf: jnp.asarray(leaf)[index], policy.params)
    trainer = make_trainer(config, opts.algorithm)
    n = env_params.n_agents
    labels = [agent_label(k) for k in range(n)]

    def q_values(state: core.EnvState) -> tuple[np.ndarray, jax.Array]:
        obs = core.observe(state, env_params)
        return np.asarray(trainer.networks.apply(params["agents"], obs)), obs

    def q_total(q: np.ndarray, obs: jax.Array, actions: np.ndarray) -> float:
        taken = jnp.asarray(q[np.arange(n), actions])
        return float(np.asarray(trainer.mixer.apply(params["mixer"], taken, obs)))

    states = episode_states(trajectory)
    rewards = np.asarray(trajectory.rewards)
    returns = np.asarray(trajectory.returns())
    print(f"{opts.run_dir} {opts.algorithm} seed {seed}, after {policy.episodes_done} episodes:")
    print("returns " + ", ".join(f"{labels[k]} {returns[k]:.1f}" for k in range(n)))
    seen: dict[bytes, int] = {}
    for t, state in enumerate(states):
        q, obs = q_values(state)
        greedy = q.argmax(axis=1)
        key = np.asarray(state.positions).tobytes() + np.asarray(state.consumed).tobytes()
        print(f"-- step {t}" + (f", rewards {rewards[t - 1].tolist()}" if t else ""))
        print(render.render_text(env_params, state))
        if t == len(states) - 1:
            break
        print(
            "greedy: "
            + ", ".join(f"{labels[k]} {ACTION_NAMES[greedy[k]]}" for k in range(n))
            + f"; Q_total {q_total(q, obs, greedy):.2f}"
        )
        if key in seen:
            print(f"\nstep {t} repeats step {seen[key]}: the greedy policy cycles from here on.")
            for k in range(n):
                others = [
                    f"{ACTION_NAMES[a]} {q[k, a]:.2f} (Q_total {q_total(q, obs, np.where(np.arange(n) == k, a, greedy)):.2f})"
                    for a in range(q.shape[1])
                ]
                print(f"  {labels[k]}: " + ", ".join(others))
            break
        seen[key] = t


if __name__ == "__main__":
    main()
