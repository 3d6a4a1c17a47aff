"""Where one episode of the trainer spends its time: each part timed alone.

At the paper's shape (10 seeds x 4 agents, 2x128 MLPs, batch 32, m = 10 updates per episode),
single-threaded XLA, each part jitted as a ``vmap`` over seeds of a ``lax.scan`` over distinct
inputs (so that nothing is hoisted out of the loop), timed after a warm-up:

- ``online forward``: the agent networks on a batch (one of the TD loss's two forward passes);
- ``online + target forward``: the TD loss without its gradient;
- ``loss + gradient``: ``value_and_grad`` of the TD loss;
- ``Adam``: the optimizer's update and ``apply_updates`` on given gradients;
- ``one update``: gradient and Adam, the floor's unit (``bench_trainer.py``);
- ``replay sample``: one batch drawn from a full replay memory;
- ``acting``: every seed's epsilon-greedy training rollout, in the two orders of
  ``coadapt.learn.chunk.act_batch``: seed by seed (the CPU chunk's: each seed stops at its
  own episode's end) and as one batch (other platforms': until every seed's episode ended);
- ``episode``: one whole trainer episode (the chunk program; the greedy test every
  ``test_every`` episodes amortised).

    python benchmarks/profile_episode.py [--seeds 10] [--reps 200] [--algorithm ca-vdn]
    python benchmarks/profile_episode.py --checkpoint runs/paper-v5/checkpoints/vdn/seeds-0-4.npz

With ``--checkpoint`` (a shard checkpoint of a finished run, ``runs/<run>/checkpoints/<alg>/``;
checked against that run's ``config.toml``) acting and the trainer's episodes
continue that shard's trained state, so that episodes are as long as that run's late ones;
without it the networks are untrained and nearly every episode runs ``max_steps`` steps.

Prints milliseconds per episode for each part (the per-update parts times m).
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from pathlib import Path

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.config.load import load_config  # noqa: E402
from coadapt.learn.chunk import act_batch, run_chunk  # noqa: E402
from coadapt.learn.replay import replay_sample  # noqa: E402
from coadapt.store.checkpoints import read_meta, restore_state  # noqa: E402
from coadapt.store.provenance import read_run_config  # noqa: E402


def _timed(fn, *args) -> float:
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def trained_state(checkpoint: Path) -> tuple:
    """``(trainer, state, episodes done)`` of a shard checkpoint in a run folder's
    ``checkpoints/<algorithm>/``, checked against that run's config as ``--resume`` checks."""
    run = checkpoint.resolve().parents[2]
    config = read_run_config(run)
    meta = read_meta(checkpoint)
    trainer = make_trainer(config, str(meta["algorithm"]))
    template = jax.eval_shape(lambda: trainer.init_batch([int(x) for x in meta["seeds"]]))
    fix = f"give a shard checkpoint of {str(run)!r}"
    meta, state, _ = restore_state(checkpoint, template, config, fix=fix)
    return trainer, state, int(meta["episodes_done"])


def profile(
    algorithm: str, seeds: int, reps: int, checkpoint: Path | None = None
) -> dict[str, float]:
    """Seconds per episode of each part (all seeds together)."""
    if checkpoint is None:
        trainer = make_trainer(load_config(preset="paper"), algorithm)
        state, first = trainer.init_batch(list(range(seeds))), 0
    else:
        trainer, state, first = trained_state(checkpoint)
        seeds = int(state.key.shape[0])
    s = trainer.spec
    key = jax.random.PRNGKey(0)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    shape = (seeds, reps, s.learning.batch_size)
    batches = {
        "obs": jax.random.uniform(k1, (*shape, s.obs_dim)),
        "next_obs": jax.random.uniform(k2, (*shape, s.obs_dim)),
        "actions": jax.random.randint(k3, (*shape, s.n_agents), 0, 5),
        "rewards": jax.random.normal(k4, (*shape, s.n_agents)),
        "terminated": jnp.zeros(shape, bool),
    }
    weights = trainer.base_weights

    def scan_seed(step):
        def per_seed(carry, xs):
            return jax.lax.scan(step, carry, xs)

        return jax.jit(jax.vmap(per_seed))

    def forward(params, batch):
        return trainer.networks.apply(params["agents"], batch["obs"]).sum()

    def loss(params, batch):
        return trainer.td_loss(params, params, batch, weights)

    def grad(params, batch):
        return jax.value_and_grad(trainer.td_loss)(params, params, batch, weights)

    def adam(params, opt_state, grads):
        upd, opt_state = trainer.optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, upd), opt_state

    params = state.params
    out: dict[str, float] = {}

    def per_update(name, step, carry):
        t = _timed(scan_seed(step), carry, batches)
        out[name] = t / reps * s.learning.updates_per_episode

    per_update(
        "online forward",
        lambda c, b: ((c[0] + forward(c[1], b), c[1]), None),
        (jnp.zeros(seeds), params),
    )
    per_update("online + target forward", lambda c, b: ((c[0] + loss(c[1], b), c[1]), None),
               (jnp.zeros(seeds), params))  # fmt: skip

    def step_grad(c, b):
        value, g = grad(c[1], b)
        # The gradient feeds the carry (so it is computed), the parameters stay fixed.
        return (c[0] + value + jax.tree_util.tree_reduce(
            lambda a, x: a + x.sum(), g, 0.0), c[1]), None  # fmt: skip

    per_update("loss + gradient", step_grad, (jnp.zeros(seeds), params))

    def step_adam(c, b):
        p, o = c
        g = jax.tree_util.tree_map(lambda x: x * b["rewards"][0, 0], p)
        return adam(p, o, g), None

    per_update("Adam (+ scaling the gradient)", step_adam, (params, state.opt_state))

    def step_update(c, b):
        p, o = c
        _, g = grad(p, b)
        return adam(p, o, g), None

    per_update("one update (gradient + Adam)", step_update, (params, state.opt_state))

    # A full replay memory: its arrays at capacity, size = capacity.
    replay = state.replay.replace(size=jnp.full((seeds,), state.replay.capacity, jnp.int32))
    keys = jax.vmap(lambda k: jax.random.split(k, reps))(jax.random.split(key, seeds))

    def sample_scan(replay, keys):
        def one(acc, k):
            b = replay_sample(replay, k, s.learning.batch_size)
            return acc + b["obs"].sum() + b["rewards"].sum(), None

        return jax.lax.scan(one, 0.0, keys)[0]

    t = _timed(jax.jit(jax.vmap(sample_scan)), replay, keys)
    out["replay sample"] = t / reps * s.learning.updates_per_episode

    def act_scan(batch_state, order):
        def one(acc, e):
            _, valid, returns = act_batch(trainer, batch_state, e, order)
            return acc + returns.sum() + valid.sum(), valid.sum(axis=-1)

        return jax.lax.scan(one, 0.0, first + jnp.arange(reps, dtype=jnp.int32))

    for order, name in (("seed_by_seed", "seed by seed, CPU"), ("batched", "one batch")):
        act = jax.jit(functools.partial(act_scan, order=order))
        t = _timed(act, state)
        out[f"acting ({name})"] = t / reps
    lengths = act(state)[1]  # (reps, seeds)
    print(
        f"acting: {float(lengths.mean()):.1f} steps per episode on average, the longest of "
        f"the {seeds} seeds' {float(lengths.max(axis=-1).mean()):.1f} (of {s.max_steps})"
    )

    state, m = run_chunk(trainer, state, first, reps)
    jax.block_until_ready(m)
    start = time.perf_counter()
    state, m = run_chunk(trainer, state, first + reps, reps)
    jax.block_until_ready(m)
    out["episode (trainer)"] = (time.perf_counter() - start) / reps
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--algorithm", default="ca-vdn")
    ap.add_argument("--checkpoint", type=Path, help="a finished run's shard checkpoint")
    args = ap.parse_args()
    parts = profile(args.algorithm, args.seeds, args.reps, args.checkpoint)
    episode = parts["episode (trainer)"]
    what = str(args.checkpoint) if args.checkpoint else f"{args.algorithm}, {args.seeds} seeds"
    print(f"{what}, single-threaded XLA; ms per episode:")
    for name, seconds in parts.items():
        print(f"  {name:34s} {seconds * 1e3:8.2f} ms  ({seconds / episode:6.1%} of an episode)")


if __name__ == "__main__":
    main()
