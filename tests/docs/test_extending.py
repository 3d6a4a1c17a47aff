"""docs/extending.md: every Python block runs, in order, in one namespace, as the page shows it.

The page registers a malfunction kind (``reversed``), which clears JAX's in-memory compile
caches: it runs in a subprocess of its own, so that this worker keeps its compiled programs
and its registry of the shipped kinds.
"""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.env import core, rules
from coadapt.env.malfunctions import parse_malfunction
from coadapt.errors import CoadaptError
from tests.docs.test_python_snippets import python_blocks

DOC = Path(__file__).resolve().parents[2] / "docs" / "extending.md"


def test_the_page_has_one_block_per_component() -> None:
    headings = [line for line in DOC.read_text().splitlines() if line.startswith("## ")]
    assert headings == [
        "## A malfunction kind",
        "## A mixer",
        "## A layout",
        "## A relational network",
    ]
    assert len(python_blocks(DOC)) == 4


def run_page() -> dict[str, Any]:
    """The blocks, in order, in one fresh module (as a script runs them: flax's dataclasses
    look their module up), without this file's ``__future__`` imports."""
    page = types.ModuleType("extending_doc")
    sys.modules[page.__name__] = page
    try:
        for i, code in enumerate(python_blocks(DOC)):
            exec(compile(code, f"{DOC}, block {i + 1}", "exec", dont_inherit=True), vars(page))
    finally:
        del sys.modules[page.__name__]
    return vars(page)


def test_every_block_runs_in_order_in_one_namespace(cli_env: dict) -> None:
    root = DOC.parents[1]
    code = "from tests.docs.test_extending import check_page; check_page()"
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=root, env=cli_env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert done.stdout.strip().endswith("page checked")


def check_page() -> None:
    """Run the page and check what its blocks built (in the subprocess above)."""
    ns = run_page()
    # The new kind is a real kind: parsed, stepped, and reversed the chosen move.
    assert parse_malfunction("reversed") == (ns["REVERSED"], 0, 0.0)
    assert rules.kind_of(ns["REVERSED"]).name == "reversed"
    # agent_2 (below agent_0) chooses down, goes up, and pushes the idle agent_0 up a row.
    params = core.make_params("paper", malfunctions={"agent_2": "reversed"})
    _, state = core.reset(jax.random.key(0), params)
    chosen = jnp.array([rules.IDLE, rules.IDLE, rules.DOWN, rules.IDLE])
    _, after, _, _, _, info = jax.jit(core.step)(jax.random.key(3), state, chosen, params)
    assert np.asarray(info["effective_actions"]).tolist() == [4, 4, rules.UP, 4]
    assert np.asarray(after.positions).tolist() == [[0, 1], [1, 2], [2, 1], [2, 2]]
    # The mixer: a scalar per state, and the loss it trained fell.
    assert ns["mixer"].apply(ns["mixer_params"], ns["agent_qs"], jnp.zeros(12)).shape == ()
    assert np.isfinite(ns["losses"]).all() and ns["losses"][-1] < ns["losses"][0]
    # The layout's optimum and the ring's weights.
    assert ns["best"].length == 2 and ns["best"].agent_returns == (8.0, 8.0)
    np.testing.assert_allclose(ns["ring"].weights.sum(axis=0), 1.5)
    print("page checked")


def test_the_page_leaves_this_process_alone() -> None:
    """Only the shipped kinds are known here, whatever ran before."""
    assert [k.name for k in rules.MALFUNCTION_KINDS] == ["none", "immobile", "one-way", "erratic"]
    with pytest.raises(CoadaptError, match="unknown malfunction 'reversed'"):
        parse_malfunction("reversed")
