"""The malfunction kinds' table (env/rules.py): the shipped kinds through it, and a kind added
to it reaching the grammar, the step, the readback and the solver's determinism check."""

from __future__ import annotations

from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.env import core, rules
from coadapt.env.malfunctions import describe_device, is_stochastic, parse_malfunction
from coadapt.errors import CoadaptError
from coadapt.solver import check_deterministic


@pytest.fixture
def kinds() -> Iterator[None]:
    """Put the table back: a test's kind must not reach the tests after it."""
    saved = list(rules.MALFUNCTION_KINDS)
    try:
        yield
    finally:
        rules.MALFUNCTION_KINDS[:] = saved
        jax.clear_caches()


def test_the_shipped_kinds_are_rows_of_the_table() -> None:
    table = [(k.name, k.argument, k.random) for k in rules.MALFUNCTION_KINDS]
    assert table == [
        ("none", None, False),
        ("immobile", None, False),
        ("one-way", "direction", False),
        ("erratic", "probability", True),
    ]
    assert (rules.HEALTHY, rules.IMMOBILE, rules.ONE_WAY, rules.ERRATIC) == (0, 1, 2, 3)
    assert [k.form for k in rules.MALFUNCTION_KINDS[1:]] == [
        "immobile",
        "one-way:<up|down|left|right>",
        "erratic:<p>",
    ]
    erratic = rules.kind_of(rules.ERRATIC)
    assert erratic.stochastic(0.3) and not erratic.stochastic(0.0)
    with pytest.raises(
        CoadaptError, match=r"use immobile, one-way:<up\|down\|left\|right> or erratic:<p>$"
    ):
        parse_malfunction("broken")


def test_a_code_past_the_table_acts_healthy() -> None:
    actions = jnp.array([0, 1, 2, 3], jnp.int32)
    kind = jnp.full(4, len(rules.MALFUNCTION_KINDS), jnp.int32)
    out = rules.effective_actions(
        jax.random.key(0), actions, kind, jnp.zeros(4, jnp.int32), jnp.ones(4)
    )
    assert out.tolist() == [0, 1, 2, 3]


@pytest.mark.usefixtures("kinds")
def test_a_registered_random_kind_steps_reads_back_and_is_refused_by_the_solver() -> None:
    def slippery(actions, direction, prob, draws):  # type: ignore[no-untyped-def]
        """With probability p the move is lost (idle)."""
        return jnp.where(draws.uniform < prob, rules.IDLE, actions)

    code = rules.register_malfunction(
        rules.MalfunctionKind("slippery", slippery, argument="probability", random=True)
    )
    assert code == 4 and parse_malfunction("Slippery:1") == (4, 0, 1.0)
    params = core.make_params(
        "paper", malfunctions={"agent_1": "slippery:1", "agent_2": "slippery:0"}
    )
    _, state = core.reset(jax.random.key(0), params)
    chosen = jnp.array([rules.UP, rules.UP, rules.DOWN, rules.IDLE])
    _, after, *_, info = jax.jit(core.step)(jax.random.key(5), state, chosen, params)
    assert np.asarray(info["effective_actions"]).tolist() == [
        rules.UP,
        rules.IDLE,
        rules.DOWN,
        rules.IDLE,
    ]
    assert np.asarray(after.positions).tolist() == [[0, 1], [1, 2], [3, 1], [2, 2]]
    assert describe_device(params.malfunctions) == {
        "agent_1": "slippery:1",
        "agent_2": "slippery:0",
    }
    assert is_stochastic({"agent_1": "slippery:0.5"}) and not is_stochastic(
        {"agent_2": "slippery:0"}
    )
    with pytest.raises(CoadaptError, match="agent_1 is slippery; use immobile, one-way or no"):
        check_deterministic(params)
    with pytest.raises(CoadaptError, match=r"erratic:<p> or slippery:<p>$"):
        parse_malfunction("broken")
    with pytest.raises(CoadaptError, match="p must be a number in \\[0, 1\\], e.g. slippery:0.3"):
        parse_malfunction("slippery:2")


@pytest.mark.usefixtures("kinds")
def test_a_kind_needs_a_new_lower_case_name_and_a_known_argument() -> None:
    for name in ("immobile", "none", "healthy", "", "Loud", "a:b", "two words"):
        with pytest.raises(CoadaptError, match="a name must be new and lower case"):
            rules.register_malfunction(rules.MalfunctionKind(name, lambda a, d, p, r: a))
    with pytest.raises(CoadaptError, match="argument 'speed'"):
        rules.register_malfunction(rules.MalfunctionKind("fast", lambda a, d, p, r: a, "speed"))  # type: ignore[arg-type]
    assert len(rules.MALFUNCTION_KINDS) == 4
