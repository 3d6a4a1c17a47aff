"""The mechanism behind the pre-malfunction collapse: Q-values on and off the optimal path.

    python studies/diagnose.py --out docs/images/stability --seeds 4 --episodes 3000 \
        --variant paper= --variant stable=learning.lr=1e-4

For each variant (a name and comma-separated ``--set`` overrides of the paper preset, no
malfunction, trigger off) it trains VDN, snapshots the parameters every ``--every`` episodes,
and measures at each snapshot, per seed, by independent recomputation with the environment's
own ``step``:

* ``q_start``: Q_total(start, greedy joint action), against the exact optimum's discounted
  return 23.6 and the bound 40 (no state is worth more than four resources);
* over the states that epsilon=0.2 rollouts of that snapshot visit: the share from which the
  greedy policy never finishes, and Q_total(s, greedy) minus the greedy policy's true
  discounted return from s (over ``--horizon`` steps, no truncation);
* the greedy test (team return).

Writes ``diagnosis.json`` and figures under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from stability import before_phase_config  # noqa: E402  (this folder's, as a script)

from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.env import core  # noqa: E402
from coadapt.learn.chunk import run_chunk  # noqa: E402
from coadapt.learn.trainer import Trainer  # noqa: E402

OPTIMAL_START = -16.0 + 0.99 * 40.0  # two steps: every agent pays 4, then all four consume


def greedy_value(tr: Trainer, params, state: core.EnvState, horizon: int):
    """The greedy policy's discounted team return from ``state`` (no truncation), whether it
    finishes, and Q_total(state, greedy) as the network rates it."""
    p = tr.env_params
    obs0 = core.observe(state, p)
    q0 = tr.networks.apply(params["agents"], obs0).max(-1).sum()

    def body(carry, t):
        st, done, ret = carry
        obs = core.observe(st, p)
        a = jnp.argmax(tr.networks.apply(params["agents"], obs), -1).astype(jnp.int32)
        _, st2, r, term, _, _ = core.step(jax.random.PRNGKey(0), st, a, p)
        ret = ret + jnp.where(done, 0.0, (tr.spec.learning.gamma**t) * r.sum())
        st2 = jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), st, st2)
        return (st2, done | term, ret), None

    (_, done, ret), _ = jax.lax.scan(
        body, (state, jnp.bool_(False), jnp.float32(0.0)), jnp.arange(horizon)
    )
    return q0, ret, done


def visited_states(tr: Trainer, params, key, episodes: int, eps: float):
    """States (positions, consumed) met by epsilon-greedy rollouts of ``params``."""
    keys = jax.random.split(key, episodes)
    trans, valid, _ = jax.vmap(lambda k: tr.rollout(params, tr.env_params, k, jnp.float32(eps)))(
        keys
    )
    obs = np.asarray(trans["obs"])[np.asarray(valid)]
    obs = np.unique(np.round(obs, 4), axis=0)
    n, h, w = tr.spec.n_agents, tr.env_params.height, tr.env_params.width
    pos = np.rint(obs[:, : 2 * n].reshape(-1, n, 2) * np.array([h - 1, w - 1])).astype(np.int32)
    consumed = obs[:, 2 * n :] < 0.5
    return pos, consumed


def adam_scale(tr: Trainer, opt_state) -> tuple[float, float]:
    """From Adam's moments: the median gradient RMS per weight (sqrt of the bias-corrected
    second moment) and the RMS of the step Adam takes per update."""
    adam = next(
        x
        for x in jax.tree_util.tree_leaves(opt_state, is_leaf=lambda x: hasattr(x, "nu"))
        if hasattr(x, "nu")
    )
    count = float(np.asarray(adam.count))
    b1, b2 = 0.9, 0.999
    mu = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(adam.mu)])
    nu = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(adam.nu)])
    mu_hat, nu_hat = mu / (1 - b1**count), nu / (1 - b2**count)
    step = tr.spec.learning.lr * mu_hat / (np.sqrt(nu_hat) + tr.spec.learning.adam_eps)
    return float(np.median(np.sqrt(nu_hat))), float(np.sqrt(np.mean(step**2)))


def analyse(tr: Trainer, params_batch, key, horizon: int, opt_batch=None) -> list[dict]:
    seeds = jax.tree_util.tree_leaves(params_batch)[0].shape[0]
    _, start = core.reset(key, tr.env_params)
    gv = jax.jit(jax.vmap(lambda prm, st: greedy_value(tr, prm, st, horizon), in_axes=(None, 0)))
    out = []
    for i in range(seeds):
        params = jax.tree_util.tree_map(lambda x, i=i: x[i], params_batch)
        q_start, v_start, _ = gv(params, jax.tree_util.tree_map(lambda x: x[None], start))
        pos, consumed = visited_states(tr, params, jax.random.fold_in(key, i), 200, 0.2)
        states = core.EnvState(
            positions=jnp.asarray(pos),
            consumed=jnp.asarray(consumed),
            time=jnp.zeros(len(pos), jnp.int32),
        )
        q, v, done = (np.asarray(x) for x in gv(params, states))
        grad_rms, step_rms = (float("nan"), float("nan"))
        if opt_batch is not None:
            grad_rms, step_rms = adam_scale(
                tr, jax.tree_util.tree_map(lambda x, i=i: x[i], opt_batch)
            )
        out.append(
            {
                "grad_rms": grad_rms,
                "step_rms": step_rms,
                "q_start": float(q_start[0]),
                "v_start": float(v_start[0]),
                "states": len(pos),
                "never_finish": float((~done).mean()),
                "overestimate_all": float((q - v).mean()),
                "overestimate_failing": float((q - v)[~done].mean()) if (~done).any() else 0.0,
                "q_failing": float(q[~done].mean()) if (~done).any() else float("nan"),
                "v_failing": float(v[~done].mean()) if (~done).any() else float("nan"),
                "q_max": float(q.max()),
            }
        )
    return out


def run_variant(name: str, overrides: list[str], args) -> dict:
    cfg = before_phase_config("paper", args.episodes, args.seeds, overrides)
    tr = make_trainer(cfg, "vdn")
    state = tr.init_batch(cfg.seed_list)
    snaps, tests = [], []
    key = jax.random.PRNGKey(12345)
    for start in range(0, args.episodes, args.every):
        state, m = run_chunk(tr, state, start, args.every)
        t = np.asarray(m["test_reward"])
        tests.append(t[~np.isnan(t[:, 0, 0])].sum(-1))
        snaps.append(
            {
                "episode": start + args.every,
                "seeds": analyse(tr, state.params, key, args.horizon, state.opt_state),
            }
        )
        print(name, start + args.every, [round(s["q_start"], 1) for s in snaps[-1]["seeds"]])
    team = np.concatenate(tests)
    return {"name": name, "overrides": overrides, "snapshots": snaps, "test_team": team.tolist()}


def figures(results: list[dict], out: Path, test_every: int) -> None:
    import matplotlib.pyplot as plt

    panels = [
        ("q_start", "Q_total(start, greedy)"),
        ("never_finish", "visited states where greedy never finishes"),
        ("overestimate_failing", "Q_total - true greedy return, those states"),
        ("grad_rms", "gradient RMS per weight (median)"),
        ("step_rms", "Adam step per update (RMS per weight)"),
    ]
    fig, axes = plt.subplots(
        len(results), 1 + len(panels), figsize=(23, 3.3 * len(results)), squeeze=False
    )
    for row, res in zip(axes, results, strict=True):
        eps = [s["episode"] for s in res["snapshots"]]
        seeds = len(res["snapshots"][0]["seeds"])
        team = np.asarray(res["test_team"])
        t_eps = np.arange(team.shape[0]) * test_every
        for i in range(seeds):
            row[0].plot(t_eps, team[:, i], lw=0.7)
            for ax, (key, _) in zip(row[1:], panels, strict=True):
                ax.plot(eps, [s["seeds"][i][key] for s in res["snapshots"]], marker=".", lw=0.8)
        row[0].axhline(24, ls="--", c="k", lw=0.8)
        row[0].set_ylim(-250, 40)
        row[0].set_title(f"{res['name']}: greedy test, team (optimum 24)", fontsize=9)
        row[1].axhline(OPTIMAL_START, ls="--", c="k", lw=0.8, label="exact 23.6")
        row[1].axhline(40, ls=":", c="r", lw=0.8, label="bound 40")
        row[1].legend(fontsize=7)
        row[2].set_ylim(-0.02, 1.02)
        row[4].set_yscale("log")
        row[4].set_ylim(1e-3, 1e-1)
        row[5].set_yscale("log")
        row[5].set_ylim(5e-6, 5e-4)
        for ax, (_, title) in zip(row[1:], panels, strict=True):
            ax.set_title(title, fontsize=9)
        for ax in row:
            ax.set_xlabel("episode", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "diagnosis.png", dpi=100)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/diagnosis")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--horizon", type=int, default=400)
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--replot", action="store_true", help="redraw from OUT/diagnosis.json")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        figures(json.loads((out / "diagnosis.json").read_text()), out, 50)
        return
    variants = args.variant or ["paper="]
    results = []
    for item in variants:
        name, _, sets = item.partition("=")
        overrides = [s for s in sets.split(",") if s]
        results.append(run_variant(name, overrides, args))
    (out / "diagnosis.json").write_text(json.dumps(results))
    figures(results, out, 50)


if __name__ == "__main__":
    main()
