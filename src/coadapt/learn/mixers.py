"""Mixers: how per-agent values form ``Q_total`` (paper, "Value Function Factorization").

- ``none`` (IQL): no mixing; each agent is trained on its own relational reward.
- ``sum`` (VDN): ``Q_total = sum_i Q_i``.
- ``qmix``: ``Q_total = f_s(Q_1..Q_n)`` with ``dQ_total/dQ_i >= 0`` by non-negative,
  state-conditioned hypernetwork weights (Rashid et al. 2018).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from coadapt.learn.networks import Dense
from coadapt.numerics import fixed_order_sum


class QMixer(nn.Module):
    """The monotonic QMIX mixer; ``abs`` on the hypernetwork weights enforces monotonicity."""

    n_agents: int
    embed_dim: int = 32
    hypernet_hidden: int = 64

    @nn.compact
    def __call__(self, agent_qs: jax.Array, state: jax.Array) -> jax.Array:
        w1 = Dense(self.n_agents * self.embed_dim, name="hyper_w1_out")(
            nn.relu(Dense(self.hypernet_hidden, name="hyper_w1_in")(state))
        )
        w1 = jnp.abs(w1).reshape(*state.shape[:-1], self.n_agents, self.embed_dim)
        b1 = Dense(self.embed_dim, name="hyper_b1")(state)
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", agent_qs, w1) + b1)
        w2 = jnp.abs(
            Dense(self.embed_dim, name="hyper_w2_out")(
                nn.relu(Dense(self.hypernet_hidden, name="hyper_w2_in")(state))
            )
        )
        b2 = Dense(1, name="hyper_b2_out")(
            nn.relu(Dense(self.embed_dim, name="hyper_b2_in")(state))
        )
        return fixed_order_sum(hidden * w2, axis=-1) + b2[..., 0]


class Mixer:
    """One interface over the three mixers: ``init(key) -> params``, ``apply(params, qs, state)``.

    ``apply`` returns ``(..., n)`` for ``none`` (per-agent values) and ``(...)`` otherwise.
    """

    def __init__(
        self,
        kind: str,
        n_agents: int,
        state_dim: int,
        embed_dim: int = 32,
        hypernet_hidden: int = 64,
    ):
        if kind not in ("none", "sum", "qmix"):
            raise ValueError(f"unknown mixer {kind!r}")
        self.kind = kind
        self.n_agents = n_agents
        self.state_dim = state_dim
        self.qmix = QMixer(n_agents, embed_dim, hypernet_hidden)

    @property
    def per_agent(self) -> bool:
        return self.kind == "none"

    def init(self, key: jax.Array) -> Any:
        if self.kind != "qmix":
            return {}
        return self.qmix.init(key, jnp.zeros((self.n_agents,)), jnp.zeros((self.state_dim,)))

    def apply(self, params: Any, agent_qs: jax.Array, state: jax.Array) -> Any:
        if self.kind == "none":
            return agent_qs
        if self.kind == "sum":
            return fixed_order_sum(agent_qs, axis=-1)
        return self.qmix.apply(params, agent_qs, state)
