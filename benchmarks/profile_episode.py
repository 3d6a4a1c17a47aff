"""Where one episode of the trainer spends its time (issue 11): each part timed alone.

At the paper's shape (10 seeds x 4 agents, 2x128 MLPs, batch 32, m = 10 updates per episode),
single-threaded XLA, each part jitted as a ``vmap`` over seeds of a ``lax.scan`` over distinct
inputs (so that nothing is hoisted out of the loop), timed after a warm-up:

- ``online forward``: the agent networks on a batch (one of the TD loss's two forward passes);
- ``online + target forward``: the TD loss without its gradient;
- ``loss + gradient``: ``value_and_grad`` of the TD loss;
- ``Adam``: the optimizer's update and ``apply_updates`` on given gradients;
- ``one update``: gradient and Adam, the floor's unit (``bench_trainer.py``);
- ``replay sample``: one batch drawn from a full replay memory;
- ``acting``: one epsilon-greedy training rollout (``max_steps`` environment steps);
- ``episode``: one whole trainer episode (the chunk program; the greedy test every
  ``test_every`` episodes amortised).

    python benchmarks/profile_episode.py [--seeds 10] [--reps 200] [--algorithm ca-vdn]

Prints milliseconds per episode for each part (the per-update parts times m).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from coadapt.experiment.config import load_config, make_trainer  # noqa: E402
from coadapt.learn.replay import replay_sample  # noqa: E402


def _timed(fn, *args) -> float:
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def profile(algorithm: str, seeds: int, reps: int) -> dict[str, float]:
    """Seconds per episode of each part (all seeds together)."""
    config = load_config(preset="paper")
    trainer = make_trainer(config, algorithm)
    s = trainer.spec
    state = trainer.init_batch(list(range(seeds)))
    key = jax.random.PRNGKey(0)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    shape = (seeds, reps, s.batch_size)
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
        out[name] = t / reps * s.updates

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
            b = replay_sample(replay, k, s.batch_size)
            return acc + b["obs"].sum() + b["rewards"].sum(), None

        return jax.lax.scan(one, 0.0, keys)[0]

    t = _timed(jax.jit(jax.vmap(sample_scan)), replay, keys)
    out["replay sample"] = t / reps * s.updates

    def act_scan(params, keys):
        def one(acc, k):
            _, valid, returns = trainer.rollout(params, trainer.env_params, k, jnp.float32(0.1))
            return acc + returns.sum() + valid.sum(), None

        return jax.lax.scan(one, 0.0, keys)[0]

    t = _timed(jax.jit(jax.vmap(act_scan)), params, keys)
    out["acting (one rollout)"] = t / reps

    episodes = reps
    batch_state = trainer.init_batch(list(range(seeds)))
    batch_state, m = trainer.run_chunk(batch_state, 0, episodes)
    jax.block_until_ready(m)
    start = time.perf_counter()
    batch_state, m = trainer.run_chunk(batch_state, episodes, episodes)
    jax.block_until_ready(m)
    out["episode (trainer)"] = (time.perf_counter() - start) / episodes
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--algorithm", default="ca-vdn")
    args = ap.parse_args()
    parts = profile(args.algorithm, args.seeds, args.reps)
    episode = parts["episode (trainer)"]
    print(f"{args.algorithm}, {args.seeds} seeds, single-threaded XLA; ms per episode:")
    for name, seconds in parts.items():
        print(f"  {name:34s} {seconds * 1e3:8.2f} ms  ({seconds / episode:6.1%} of an episode)")


if __name__ == "__main__":
    main()
