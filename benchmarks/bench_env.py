"""Environment throughput on the CPU: jit(vmap(core.step)) and the PettingZoo wrapper.

Runs ``--steps`` joint steps of the paper's world inside one ``lax.scan`` with random actions
and auto-reset, for 1, 1,000 and 100,000 parallel environments, and prints environment steps
per second (timed after a warm-up call, with ``block_until_ready``). Then steps one PettingZoo
``ParallelEnv`` from Python. A measurement, not a test::

    .venv/bin/python benchmarks/bench_env.py --steps 100
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from coadapt.env import core, rules, wrappers  # noqa: E402


def make_rollout(params: core.EnvParams, n_envs: int, n_steps: int):  # type: ignore[no-untyped-def]
    """A jitted ``key -> total reward`` running ``n_steps`` batched steps with auto-reset."""
    batched_step = jax.vmap(core.step, in_axes=(0, 0, 0, None))
    batched_reset = jax.vmap(core.reset, in_axes=(0, None))

    def body(carry, _):  # type: ignore[no-untyped-def]
        key, states = carry
        key, k_act, k_step, k_reset = jax.random.split(key, 4)
        actions = jax.random.randint(k_act, (n_envs, params.n_agents), 0, rules.N_ACTIONS)
        _, states, rewards, terminated, truncated, _ = batched_step(
            jax.random.split(k_step, n_envs), states, actions, params
        )
        done = terminated | truncated
        _, fresh = batched_reset(jax.random.split(k_reset, n_envs), params)
        states = jax.tree.map(
            lambda new, old: jnp.where(done.reshape((-1,) + (1,) * (old.ndim - 1)), new, old),
            fresh,
            states,
        )
        return (key, states), rewards.sum()

    @jax.jit
    def rollout(key: jax.Array) -> jax.Array:
        key, k_reset = jax.random.split(key)
        _, states = batched_reset(jax.random.split(k_reset, n_envs), params)
        _, totals = jax.lax.scan(body, (key, states), None, length=n_steps)
        return totals.sum()

    return rollout


def bench_vectorised(n_envs: int, n_steps: int, repeats: int) -> tuple[float, float]:
    """``(steps per second, compile seconds)``; the best of ``repeats`` timed calls."""
    params = core.make_params("paper")
    rollout = make_rollout(params, n_envs, n_steps)
    start = time.perf_counter()
    compiled = rollout.lower(jax.random.key(0)).compile()
    compile_s = time.perf_counter() - start
    compiled(jax.random.key(0)).block_until_ready()  # warm-up run
    best = float("inf")
    for i in range(repeats):
        start = time.perf_counter()
        compiled(jax.random.key(i + 1)).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return n_envs * n_steps / best, compile_s


def bench_pettingzoo(n_steps: int) -> float:
    """Steps per second of one ``ParallelEnv`` driven from Python, resets included."""
    env = wrappers.parallel_env()
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, rules.N_ACTIONS, (n_steps, env.n_agents))
    for joint in actions[:50]:  # warm-up: compile
        env.step(dict(zip(env.possible_agents, joint.tolist(), strict=True)))
        if not env.agents:
            env.reset()
    env.reset(seed=1)
    start = time.perf_counter()
    for joint in actions:
        env.step(dict(zip(env.possible_agents, joint.tolist(), strict=True)))
        if not env.agents:
            env.reset()
    return n_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100, help="scan length (joint steps)")
    parser.add_argument(
        "--envs", type=str, default="1,1000,100000", help="comma-separated batch sizes"
    )
    parser.add_argument("--repeats", type=int, default=2, help="timed calls per size (best)")
    parser.add_argument("--pz-steps", type=int, default=3000, help="PettingZoo steps to time")
    args = parser.parse_args()

    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; paper layout (4x4, 4 agents)")
    print(f"{'parallel envs':>14} {'env steps/s':>14} {'compile s':>10}")
    for n_envs in (int(x) for x in args.envs.split(",")):
        rate, compile_s = bench_vectorised(n_envs, args.steps, args.repeats)
        print(f"{n_envs:>14,} {rate:>14,.0f} {compile_s:>10.2f}")
    rate = bench_pettingzoo(args.pz_steps)
    print(f"PettingZoo ParallelEnv, 1 env from Python: {rate:,.0f} steps/s")


if __name__ == "__main__":
    main()
