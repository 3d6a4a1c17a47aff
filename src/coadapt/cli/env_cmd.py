"""``coadapt env``: show a layout, a short demo of the grid world, and its exact optimum.

``coadapt env show`` prints a layout; ``coadapt env demo`` prints the paper's world, a seeded
uniformly random rollout and the exact optimum with and without ``agent_3`` immobile;
``coadapt env solve`` prints the best joint plan of an instance (:mod:`coadapt.solver`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import typer

from coadapt.errors import CoadaptError, UserError

env_app = typer.Typer(
    name="env",
    help="The multi-robot grid world: show a layout, run a demo, solve an instance exactly.",
    no_args_is_help=True,
)

LAYOUT_HELP = (
    "A preset (paper, wide6, big6x6, six-agents), a text file, or rows of '.', '*' and agent "
    "digits separated by '/' (e.g. '0*1/*..')."
)
#: States the demo's solver may expand per joint action it tries: about 20M core.step calls.
DEMO_TRANSITION_BUDGET = 20_000_000

ColorOption = typer.Option(
    None,
    "--color/--no-color",
    help="Agents in the paper colours (default: on a terminal, unless NO_COLOR is set).",
)


def use_color(color: bool | None) -> bool:
    """``--color``/``--no-color`` if given; else colour on a terminal unless ``NO_COLOR`` is
    set (https://no-color.org)."""
    if color is not None:
        return color
    return sys.stdout.isatty() and not os.environ.get("NO_COLOR")


def register(app: typer.Typer) -> None:
    """Add the ``env`` command group to the main app."""
    app.add_typer(env_app, name="env")


def layout_spec(text: str) -> str:
    """A ``--layout`` value as :func:`coadapt.env.layouts.get_layout` takes it."""
    from coadapt.env.layouts import PRESETS

    if text in PRESETS:
        return text
    if not text.strip():  # as a path, "" is the current folder
        raise UserError("--layout is empty; give a layout file, a preset or a text layout")
    try:
        is_file, is_dir = Path(text).is_file(), Path(text).is_dir()
    except (OSError, ValueError):  # not a usable file name, e.g. far too long
        is_file = is_dir = False
    if is_dir:
        raise UserError(
            f"--layout {text!r} is a folder; give a layout file, a preset or a text layout"
        )
    if is_file:
        try:
            return Path(text).read_bytes().decode("utf-8")
        except UnicodeDecodeError:
            raise UserError(f"--layout file {text!r} is not UTF-8 text") from None
    return text.replace("\\n", "\n").replace("/", "\n")


def parse_malfunctions(specs: list[str], n_agents: int) -> dict[str, str]:
    """``["agent_3:immobile", "agent_1:one-way:up"]`` to ``{"agent_3": "immobile", ...}``."""
    from coadapt.env import core

    out: dict[str, str] = {}
    for spec in specs:
        agent, sep, kind = spec.partition(":")
        if not sep or not agent.strip() or not kind.strip():
            raise UserError(
                f"bad --malfunction {spec!r}; use AGENT:KIND, e.g. agent_3:immobile, "
                "agent_1:one-way:up or agent_2:erratic:0.3"
            )
        name = f"agent_{core.agent_index(agent.strip(), n_agents)}"
        if name in out:
            raise UserError(f"--malfunction names {name} twice; give one malfunction per agent")
        out[name] = kind.strip()
    return out


def make_instance(layout: str, max_steps: int | None, malfunctions: list[str]) -> Any:
    """Validated :class:`~coadapt.env.core.EnvParams` from the command-line options."""
    from coadapt.env import core
    from coadapt.env.layouts import get_layout

    grid = get_layout(layout_spec(layout))
    return core.make_params(
        layout=grid,
        max_steps=max_steps,
        malfunctions=parse_malfunctions(malfunctions, grid.n_agents),
    )


def _describe_malfunctions(params: Any) -> str:
    """``agent_3 immobile, agent_1 one-way:up`` or ``none``."""
    from coadapt.env.malfunctions import describe_device

    active = describe_device(params.malfunctions)
    return ", ".join(f"{agent} {kind}" for agent, kind in active.items()) or "none"


def _agent_name(k: int) -> str:
    from coadapt.env import core

    return f"agent_{k} ({core.agent_label(k)})"


def _format_number(x: float) -> str:
    return f"{x:g}"


def _plan_states(params: Any, plan: list[tuple[int, ...]]) -> list[Any]:
    """The reset state and the state after each joint action of ``plan`` (via core.step)."""
    import jax

    from coadapt.env import render

    return render.rollout_states(params, plan, jax.random.PRNGKey(0))


def _action_line(actions: tuple[int, ...] | list[int]) -> str:
    from coadapt.env import rules

    return ", ".join(f"agent_{k} {rules.ACTION_NAMES[a]}" for k, a in enumerate(actions))


def _print_frames(
    params: Any, states: list[Any], plan: list[tuple[int, ...]], color: bool, only: set[int] | None
) -> None:
    """Each frame, with the joint action that led to it; ``only`` picks frame indices."""
    from coadapt.env import render

    for t, state in enumerate(states):
        if only is not None and t not in only:
            continue
        if t > 0:
            typer.echo(f"-- actions: {_action_line(plan[t - 1])}")
        typer.echo(render.render_text(params, state, color=color))
        typer.echo("")


def _print_returns(agent_returns: tuple[float, ...] | list[float]) -> None:
    for k, value in enumerate(agent_returns):
        typer.echo(f"  {_agent_name(k)}: {_format_number(value)}")


@env_app.command("show")
def show(
    layout: str = typer.Option("paper", "--layout", "-l", help=LAYOUT_HELP),
    color: bool | None = ColorOption,
) -> None:
    """Print a layout: agents are digits, '*' resources, '.' empty cells."""
    import jax

    from coadapt.env import core, render

    params = make_instance(layout, None, [])
    _, state = core.reset(jax.random.PRNGKey(0), params)
    typer.echo(render.render_text(params, state, color=use_color(color)))
    names = ", ".join(_agent_name(k) for k in range(params.n_agents))
    typer.echo(f"agents: {names}; {params.n_resources} resources")


@env_app.command("solve")
def solve(
    layout: str = typer.Option("paper", "--layout", "-l", help=LAYOUT_HELP),
    max_steps: int | None = typer.Option(
        None, "--max-steps", help="Episode limit (default: the preset's, 25 for paper)."
    ),
    malfunction: list[str] = typer.Option(
        [],
        "--malfunction",
        "-m",
        help="AGENT:KIND, e.g. agent_3:immobile or agent_1:one-way:up; repeat for several. "
        "Erratic malfunctions are refused (the solver needs a deterministic world).",
    ),
    weights: str = typer.Option(
        "self",
        "--weights",
        "-w",
        help="Relational network whose team reward (eq. 2) is maximized: self, "
        "support:agent_3 or support:agent_1,agent_3.",
    ),
    max_states: int | None = typer.Option(
        None,
        "--max-states",
        help="Give up past this many expanded states (default 2,000,000).",
    ),
    max_seconds: float | None = typer.Option(
        None,
        "--max-seconds",
        help="Give up after this many seconds from the command's start: building, compiling "
        "and searching (default 120; inf for no limit).",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object only."),
    color: bool | None = ColorOption,
) -> None:
    """The joint plan with the best team return, found by exact search over joint states.

    Team and per-agent returns are the plan's plain (unweighted) rewards; with --weights the
    plan maximizes the relational team reward instead.
    """
    began = time.perf_counter()  # the time budget counts from here
    from coadapt import solver
    from coadapt.relations import parse_relations

    params = make_instance(layout, max_steps, malfunction)
    network = parse_relations(weights, params.n_agents)
    solver.check_deterministic(params)
    limit = solver.DEFAULT_MAX_STATES if max_states is None else max_states
    if limit < 1:
        raise UserError(f"--max-states must be at least 1, got {limit}")
    seconds_limit = solver.DEFAULT_MAX_SECONDS if max_seconds is None else max_seconds
    if not seconds_limit > 0:
        raise UserError(f"--max-seconds must be a positive number, got {seconds_limit}")

    def progress(states: int, seconds: float, phase: str) -> None:
        typer.echo(
            f"{phase}: {states} states expanded in {seconds:.0f} s (budget {limit} states, "
            f"{seconds_limit:g} s)",
            err=True,
        )

    solution = solver.solve(
        params,
        network,
        max_states=limit,
        max_seconds=seconds_limit,
        progress=progress,
        started=began,
    )
    seconds = time.perf_counter() - began
    if as_json:
        typer.echo(json.dumps(solution_json(solution)))
        return
    coefficients = ", ".join(_format_number(c) for c in solution.coefficients)
    typer.echo(
        f"Exact optimum: {params.height}x{params.width} grid, {params.n_agents} agents, "
        f"{params.n_resources} resources, {params.max_steps} steps; malfunctions: "
        f"{_describe_malfunctions(params)}; weights: {weights} (reward coefficients "
        f"{coefficients})"
    )
    typer.echo("")
    _print_frames(
        params, _plan_states(params, solution.plan), solution.plan, use_color(color), None
    )
    typer.echo("Per-agent returns:")
    _print_returns(solution.agent_returns)
    typer.echo(
        f"Team return {_format_number(solution.team_return)}, weighted return "
        f"{_format_number(solution.weighted_return)}, length {solution.length} steps "
        f"({solution.visited_states} states expanded in {seconds:.1f} s)"
    )


def solution_json(solution: Any) -> dict[str, Any]:
    """The ``--json`` object: unweighted returns, length and the plan in agent order."""
    return {
        "team_return": float(solution.team_return),
        "agent_returns": {f"agent_{k}": float(v) for k, v in enumerate(solution.agent_returns)},
        "length": int(solution.length),
        "plan": [list(actions) for actions in solution.plan],
    }


@env_app.command("demo")
def demo(
    seed: int = typer.Option(0, "--seed", help="Seed of the random rollout."),
    layout: str = typer.Option("paper", "--layout", "-l", help=LAYOUT_HELP),
    color: bool | None = ColorOption,
) -> None:
    """A tour of the grid world: the layout, a random rollout and the exact optimum."""
    import jax
    import numpy as np

    from coadapt import solver
    from coadapt.env import core, render, rules
    from coadapt.env.rollout import episode_states, random_episode

    if not 0 <= seed < 2**32:
        # jax.random.PRNGKey takes at most 64 bits; one range for every seed on the CLI.
        raise UserError(f"--seed must be between 0 and {2**32 - 1}, got {seed}")
    params = make_instance(layout, None, [])
    n = params.n_agents
    _, state = core.reset(jax.random.PRNGKey(seed), params)
    typer.echo(
        f"The grid world ({params.height}x{params.width}, {n} agents, up to "
        f"{params.max_steps} steps):"
    )
    typer.echo(render.render_text(params, state, color=use_color(color)))
    typer.echo(
        f"Agents move up/down/left/right or idle and may push an idle neighbour; eating a "
        f"resource gives +{_format_number(float(params.resource_reward))}, and each step costs "
        f"{_format_number(float(params.step_penalty))} per resource left to every agent off a "
        "resource cell."
    )
    typer.echo("")

    # A uniformly random rollout, seeded, through the one rollout.
    trajectory = random_episode(jax.random.PRNGKey(seed), params)
    states = episode_states(trajectory)
    plan = [tuple(int(a) for a in row) for row in np.asarray(trajectory.actions)[: len(states) - 1]]
    returns = np.asarray(trajectory.returns(), dtype=np.float64)
    shown = {0, 1, 2, len(states) - 1}
    typer.echo(
        f"A uniformly random rollout (seed {seed}): {len(plan)} steps; frames "
        f"{', '.join(str(t) for t in sorted(shown))}:"
    )
    _print_frames(params, states, plan, use_color(color), shown)
    typer.echo("Per-agent returns of the random rollout:")
    _print_returns(tuple(returns.tolist()))
    typer.echo(f"Team return {_format_number(float(returns.sum()))}")
    typer.echo("")

    # The exact optimum, healthy and with one agent immobile (agent_3, the paper's green one).
    broken = min(3, n - 1)
    n_joint = rules.N_ACTIONS**n
    budget = max(1_000, DEMO_TRANSITION_BUDGET // n_joint)
    for title, malfunctions in (
        ("no malfunction", None),
        (f"agent_{broken} immobile", {f"agent_{broken}": "immobile"}),
    ):
        instance = core.make_params(
            layout=layout_spec(layout), malfunctions=malfunctions, max_steps=params.max_steps
        )
        began = time.perf_counter()
        try:
            solution = solver.solve(instance, max_states=budget)
        except CoadaptError as error:
            typer.echo(f"Exact optimum, {title}: not computed ({error})")
            continue
        seconds = time.perf_counter() - began
        typer.echo(
            f"Exact optimum, {title}: team return {_format_number(solution.team_return)} in "
            f"{solution.length} steps ({solution.visited_states} states, {seconds:.1f} s)"
        )
        _print_returns(solution.agent_returns)
        for t, joint in enumerate(solution.plan, start=1):
            typer.echo(f"  step {t}: {_action_line(joint)}")
    typer.echo("")
    typer.echo("Try: coadapt env solve --malfunction agent_3:immobile --weights support:agent_3")
