"""After the malfunction, seed by seed, for run folders of the paper world (docs/adaptation.md).

    python studies/ca_outcomes.py runs/paper-per-agent [runs/paper-converged ...]

For every (algorithm, seed) of each finished run folder, from its ``analysis.json`` and its
final checkpoints:

* Table I's after-phase team score and the failed agent's own score;
* episodes from the malfunction to the first greedy test at the exact new optimum;
* the trigger's firings after the first detection: episode, named agents, and what each did
  (the agents it acted on, or nothing);
* the relational network at the end (the supported agents), the exact optimum under it
  (its team return), and Q_total(s0) of the final parameters against the discounted weighted
  return of that optimal plan (Q_total(s0) estimates the discounted return under the weights;
  it needs the final checkpoints: a sweep keeps them with ``--keep-checkpoints``).

Then per run folder and algorithm: the mean and Student-t 95% interval of each figure.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from coadapt.config.bridge import (
    host_schedule,  # noqa: E402
    make_trainer,  # noqa: E402
)
from coadapt.config.load import load_config  # noqa: E402
from coadapt.env import core  # noqa: E402
from coadapt.env.malfunctions import is_stochastic  # noqa: E402
from coadapt.report.analysis import read_analysis  # noqa: E402
from coadapt.report.format import format_interval  # noqa: E402
from coadapt.report.stats import mean_ci  # noqa: E402
from coadapt.store.checkpoints import existing_shards, load_checkpoint  # noqa: E402


def final_states(run: Path, config, algorithm: str) -> dict[int, tuple]:
    """Per seed: ``(weights, Q_total(s0))`` of the final checkpoint (the greedy joint action's
    summed Q-values at the start state; VDN's Q_total, an IQL's team sum)."""
    trainer = make_trainer(config, algorithm)
    _, start = core.reset(jax.random.PRNGKey(0), trainer.env_params)
    obs0 = core.observe(start, trainer.env_params)
    out = {}
    for (first, last), path in existing_shards(run / "checkpoints", algorithm).items():
        seeds = list(range(first, last + 1))
        _, leaves, _ = load_checkpoint(path, with_metrics=False)
        template = trainer.init_batch(seeds)
        # Only the fields before the trigger's are read, so that a checkpoint written before
        # the trigger's state grew (an older run) still loads.
        flat = jax.tree_util.tree_leaves
        n_params = len(flat(template.params))
        at_weights = sum(
            len(flat(getattr(template, f.name)))
            for f in dataclasses.fields(template)
            if f.name not in ("weights", "trigger", "key")
        )
        params_all = jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(template.params), leaves[:n_params]
        )
        weights_all = np.asarray(leaves[at_weights])
        for i, seed in enumerate(seeds):
            params = jax.tree_util.tree_map(lambda x, i=i: jnp.asarray(x)[i], params_all)
            q = trainer.networks.apply(params["agents"], obs0)  # (n, A)
            q_taken = q.max(-1)
            q_total = trainer.mixer.apply(params["mixer"], q_taken, obs0)
            out[seed] = (weights_all[i], float(np.asarray(q_total)))
    return out


def discounted_plan_return(config, weights: np.ndarray, gamma: float) -> float:
    """The discounted weighted return of the exact solver's best plan under ``weights`` in the
    world at the end of training (``sum_t gamma^t sum_j c_j r_tj``); NaN in a stochastic world
    (an erratic agent), where the solver has no plan."""
    from coadapt import solver

    final = host_schedule(config).at_end()
    env = config.env
    params = core.make_params(
        env.layout, env.max_steps, dict(final), env.resource_reward, env.step_penalty
    )
    if is_stochastic(dict(final)):
        return float("nan")
    plan = solver.solve(params, weights=weights, max_seconds=600).plan
    coefficients = weights.sum(axis=0)
    _, state = core.reset(jax.random.PRNGKey(0), params)
    total = 0.0
    for t, joint in enumerate(plan):
        _, state, rewards, _, _, _ = core.step(
            jax.random.PRNGKey(t), state, jnp.asarray(joint, jnp.int32), params
        )
        total += gamma**t * float(coefficients @ np.asarray(rewards))
    return total


def main(folders: list[str]) -> None:
    for folder in folders:
        run = Path(folder)
        config = load_config(run / "config.toml")
        analysis = read_analysis(run)
        split = analysis.malfunction_episode
        failed = sorted(host_schedule(config).at_end())
        labels = list(dict.fromkeys(analysis.scores["agent"]))
        failed_labels = [labels[int(a.removeprefix("agent_"))] for a in failed]
        after = analysis.scores[analysis.scores["phase"] == "after"]
        recovery = analysis.recovery[analysis.recovery["agent"] == "team"]
        detections = analysis.detections
        plan_values: dict[bytes, float] = {}
        metrics = pd.read_parquet(
            run / "metrics.parquet", columns=["algorithm", "seed", "episode", "agent",
                                              "relation_row"]
        )  # fmt: skip
        last_ep = int(metrics["episode"].max())
        print(f"== {folder}: rearm={config.trigger.rearm}, keep_total_weight="
              f"{config.relations.keep_total_weight}, malfunction at {split}")  # fmt: skip
        for algorithm in config.algorithms:
            ends = final_states(run, config, algorithm)  # empty without final checkpoints
            last = metrics[(metrics["algorithm"] == algorithm) & (metrics["episode"] == last_ep)]
            rows = []
            for seed in config.seed_list:
                mine = after[(after["algorithm"] == algorithm) & (after["seed"] == seed)]
                score = dict(zip(mine["agent"], mine["value"], strict=True))
                rec = recovery[(recovery["algorithm"] == algorithm) & (recovery["seed"] == seed)]
                to_optimum = float(rec["episodes_to_target"].iloc[0]) if len(rec) else np.nan
                fired = detections[
                    (detections["algorithm"] == algorithm) & (detections["seed"] == seed)
                ].sort_values("episode")
                later = fired.iloc[1:]
                mine_rows = last[last["seed"] == seed].sort_values("agent")
                weights = np.stack(mine_rows["relation_row"].to_list()).astype(np.float32)
                q0 = ends[seed][1] if seed in ends else np.nan
                key = weights.tobytes()
                if key not in plan_values:
                    plan_values[key] = discounted_plan_return(
                        config, weights, config.learning.gamma
                    )
                supported = [labels[k] for k in np.flatnonzero(weights.sum(0) > 1 + 1e-6)]
                rows.append((score["team"], [score[x] for x in failed_labels], to_optimum,
                             len(later), int(sum(bool(a) for a in later["acted"])), q0,
                             plan_values[key]))  # fmt: skip
                firings = "; ".join(
                    f"{r.episode} {'+'.join(r.agents)} -> "
                    f"{'+'.join(r.acted) if r.acted else 'nothing'}"
                    for r in later.itertuples()
                )
                print(
                    f"{algorithm:7s} seed {seed}: after team {score['team']:6.1f}, "
                    + ", ".join(f"{x} {score[x]:5.1f}" for x in failed_labels)
                    + f" | first test at the optimum {to_optimum:7.0f} episodes after"
                    f" | supported {supported or 'none'} | Q_total(s0) {q0:7.2f} vs plan"
                    f" {plan_values[key]:6.2f} | later firings: {firings or 'none'}"
                )
            table = np.asarray([(r[0], *r[1], r[2], r[3], r[4], r[5]) for r in rows], float)
            names = ["team", *failed_labels, "episodes to optimum", "later firings",
                     "later firings that acted", "Q_total(s0)"]  # fmt: skip
            cells = []
            for k, name in enumerate(names):
                ci = mean_ci(table[:, k])
                cells.append(f"{name} {format_interval(ci.mean, ci.low, ci.high, 1)} (n={ci.n})")
            best = sum(analysis.optimum["after"].values()) if analysis.optimum else np.nan
            at_optimum = int((table[:, 0] >= best - 0.5).sum())
            print(f"{algorithm}: " + "; ".join(cells) + f"; runs within 0.5 of the optimum "
                  f"{best:g}: {at_optimum} of {len(rows)}")  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1:])
