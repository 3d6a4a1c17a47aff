"""The malfunction trigger's windowed drop of every run, per episode and agent (run report).

A ``detect`` trigger logs its drop (``trigger_drop`` in ``metrics.parquet``), NaN while its
ring is not full. An ``oracle`` or ``off`` trigger computes none: the drop is then recomputed
here from the logged training returns with the trigger's own
:meth:`~coadapt.adapt.trigger.MalfunctionTrigger.drop_statistics`, on a ring that holds the
last ``reference_window + window`` episodes (arming and firings, which empty a detecting
trigger's ring, are not replayed).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from coadapt.adapt.trigger import MalfunctionTrigger
from coadapt.report.tables import agent_labels

#: The columns of :func:`trigger_drops`.
DROP_COLUMNS = ("algorithm", "seed", "episode", "label", "drop")
#: Episodes per batch of recomputed rings (each ``reference_window + window`` x agents).
_BATCH = 512


def trigger_drops(metrics: pd.DataFrame, trigger: MalfunctionTrigger) -> pd.DataFrame:
    """Every run's windowed drop: the logged one in ``detect`` mode, else recomputed."""
    if trigger.mode == "detect":
        logged = metrics[["algorithm", "seed", "episode", "label", "trigger_drop"]]
        return logged.rename(columns={"trigger_drop": "drop"}).reset_index(drop=True)
    labels = agent_labels(metrics)
    drops = ring_drops(trigger)
    parts = []
    for (algorithm, seed), run in metrics.groupby(["algorithm", "seed"], sort=False):
        wide = run.pivot(index="episode", columns="label", values="train_reward").sort_index()
        values = sliding_drops(drops, trigger.buffer_length, wide[labels].to_numpy(np.float32))
        frame = pd.DataFrame(values, index=wide.index, columns=labels)
        long = frame.reset_index().melt(id_vars="episode", var_name="label", value_name="drop")
        parts.append(long.assign(algorithm=algorithm, seed=seed))
    return pd.concat(parts, ignore_index=True)[list(DROP_COLUMNS)]


def ring_drops(trigger: MalfunctionTrigger) -> Any:
    """A jitted ``rings (B, L, n), oldest first -> drops (B, n)``: the trigger's own
    statistic, on a full ring whose newest sample sits just before the write pointer 0."""

    def drop(ring: jax.Array) -> jax.Array:
        state = dataclasses.replace(
            trigger.init(ring.shape[-1]), buffer=ring, count=jnp.int32(trigger.buffer_length)
        )
        reference, _, recent = trigger.drop_statistics(state)
        return reference - recent

    return jax.jit(jax.vmap(drop))


def sliding_drops(drops: Any, length: int, returns: np.ndarray) -> np.ndarray:
    """``returns (T, n)`` -> ``(T, n)`` drops of the ring of the last ``length`` episodes
    ending at each episode (NaN before ``length`` episodes), in batches of one shape."""
    out = np.full(returns.shape, np.nan, np.float32)
    if len(returns) < length:
        return out
    rings = np.lib.stride_tricks.sliding_window_view(returns, length, axis=0)  # (R, n, L)
    for start in range(0, len(rings), _BATCH):
        batch = np.swapaxes(rings[start : start + _BATCH], 1, 2)
        size = len(batch)
        padded = np.concatenate([batch, np.repeat(batch[-1:], _BATCH - size, axis=0)])
        first = length - 1 + start
        out[first : first + size] = np.asarray(drops(padded))[:size]
    return out
