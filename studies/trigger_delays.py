"""Detection delays and false alarms of the malfunction trigger on synthetic returns.

    python studies/trigger_delays.py [--seeds 20] [--episodes 20000]

Healthy agents earn N(6, 3) per episode. From an episode after the trigger's buffer is full,
one agent's returns drop by ``D``; the study prints, per drop, the delay that
docs/adaptation.md's formula ``ceil(window * threshold / D) - 1`` predicts and the range of
delays observed over the seeds. Then it counts firings on stationary N(6, 3) and N(6, 5)
returns. Both for the shipped defaults (``[trigger]`` in the experiment config) and for the
narrower 50/200/10 detector that the unit tests use. The trigger runs as the trainer runs
it: inside a jitted ``lax.scan``.
"""

from __future__ import annotations

import argparse
import math

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.adapt import MalfunctionTrigger
from coadapt.adapt.trigger import TriggerConfig

N_AGENTS = 4
DROPS = (8.0, 11.0, 15.0, 26.0, 50.0, 100.0)


def _fired(trigger: MalfunctionTrigger, returns: jax.Array) -> jax.Array:
    steps, n = returns.shape

    def body(state, inputs):  # type: ignore[no-untyped-def]
        ret, episode = inputs
        state, firing = trigger.update(
            state, ret, episode, jnp.bool_(True), False, jnp.zeros(n, bool)
        )
        return state, firing.fired

    xs = (returns, jnp.arange(steps, dtype=jnp.int32))
    return jax.lax.scan(body, trigger.init(n), xs)[1]


_fired_jit = jax.jit(_fired, static_argnums=0)


def firings(trigger: MalfunctionTrigger, returns: np.ndarray) -> np.ndarray:
    """Episodes at which ``trigger`` fires on ``returns`` (T, n), armed throughout."""
    return np.nonzero(np.asarray(_fired_jit(trigger, jnp.asarray(returns, jnp.float32))))[0]


def predicted(trigger: MalfunctionTrigger, drop: float) -> int | None:
    if drop <= trigger.threshold:
        return None
    return math.ceil(trigger.window * trigger.threshold / drop) - 1


def delays(trigger: MalfunctionTrigger, drop: float, seeds: int) -> list[int | None]:
    start = 2 * trigger.buffer_length  # well after the buffer first fills
    out: list[int | None] = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        returns = rng.normal(6.0, 3.0, (start + 2 * trigger.window, N_AGENTS))
        returns[start:, N_AGENTS - 1] -= drop
        after = [int(t) - start for t in firings(trigger, returns) if t >= start]
        out.append(after[0] if after else None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=20_000, help="of stationary returns")
    args = ap.parse_args()
    defaults = TriggerConfig()
    detectors = {
        "defaults": MalfunctionTrigger(
            window=defaults.window,
            reference_window=defaults.reference_window,
            threshold=defaults.threshold,
            z=defaults.z,
            name_fraction=defaults.name_fraction,
        ),
        "50/200/10 (unit tests)": MalfunctionTrigger(
            window=50, reference_window=200, threshold=10.0
        ),
    }
    for name, trigger in detectors.items():
        print(
            f"\n{name}: window {trigger.window}, reference {trigger.reference_window}, "
            f"threshold {trigger.threshold:g}; {args.seeds} seeds each\n"
        )
        print("| drop `D` | predicted delay | observed delays |")
        print("| -------- | --------------- | --------------- |")
        for drop in DROPS:
            seen = delays(trigger, drop, args.seeds)
            expect = predicted(trigger, drop)
            fired = [d for d in seen if d is not None]
            observed = (
                "never fired"
                if not fired
                else f"{min(fired)} to {max(fired)}"
                + (f" ({len(seen) - len(fired)} never)" if len(fired) < len(seen) else "")
            )
            print(f"| {drop:g} | {'never fires' if expect is None else expect} | {observed} |")
        for std in (3.0, 5.0):
            total = sum(
                len(firings(trigger, np.random.default_rng(s).normal(6.0, std, (args.episodes, 4))))
                for s in range(args.seeds)
            )
            print(
                f"stationary N(6, {std:g}), {args.seeds} seeds x {args.episodes} episodes: "
                f"{total} firings"
            )


if __name__ == "__main__":
    main()
