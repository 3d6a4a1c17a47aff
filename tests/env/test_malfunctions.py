"""The malfunction schedule's host-side twin reads the entries as the device form applies them."""

from __future__ import annotations

import jax.numpy as jnp
import pytest

from coadapt.env.malfunctions import (
    HostSchedule,
    describe,
    describe_device,
    is_stochastic,
    malfunctions_from,
    schedule_from,
)
from coadapt.errors import CoadaptError

#: agent_1 one-way from 100, agent_3 immobile over [150, 200), agent_0 erratic after training.
ENTRIES = [
    ("agent_3", "immobile", 150),
    ("agent_1", "One-Way:up", 100),
    ("agent_3", "none", 200),
    ("agent_2", "erratic:0.25", 250),
    ("agent_0", "immobile", 500),
]


def test_the_host_twin_agrees_with_the_device_schedule_at_every_episode() -> None:
    host = HostSchedule.of(ENTRIES, 4, episodes=300)
    device = schedule_from(ENTRIES, 4)
    for episode in range(0, 600, 10):
        on_device = describe_device(device.malfunctions_at(jnp.int32(episode), 4))
        assert host.in_force(episode) == on_device, episode
    assert host.in_force(160) == {"agent_3": "immobile", "agent_1": "one-way:up"}


def test_first_malfunction_and_breakdowns_count_only_training_episodes() -> None:
    host = HostSchedule.of(ENTRIES, 4, episodes=300)
    assert host.first_malfunction() == 100  # agent_0's at 500 never happens
    assert host.breakdowns() == [(100, [1]), (150, [3]), (250, [2])]
    assert host.at_end() == {"agent_1": "one-way:up", "agent_2": "erratic:0.25"}
    healthy = HostSchedule.of([("agent_3", "none", 10)], 4, episodes=300)
    assert healthy.first_malfunction() is None and healthy.breakdowns() == []


def test_description_and_randomness() -> None:
    assert describe({}) == "none"
    assert describe({"agent_3": "immobile"}) == "agent_3 (green) immobile"
    assert is_stochastic({"agent_2": "erratic:0.25"})
    assert not is_stochastic({"agent_2": "erratic:0", "agent_3": "one-way:left"})
    device = malfunctions_from({"agent_2": "erratic:0.3", "agent_0": "one-way:left"}, 4)
    assert describe_device(device) == {"agent_0": "one-way:left", "agent_2": "erratic:0.3"}


def test_a_bad_entry_is_the_grammar_s_error() -> None:
    with pytest.raises(CoadaptError, match="unknown malfunction"):
        HostSchedule.of([("agent_3", "broken", 5)], 4, episodes=10)
    with pytest.raises(CoadaptError):
        HostSchedule.of([("agent_9", "immobile", 5)], 4, episodes=10)
