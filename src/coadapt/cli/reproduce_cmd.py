"""``coadapt reproduce``, ``coadapt evaluate`` and ``coadapt render``: the paper's main job.

``reproduce`` runs VDN and CA-VDN under the paper's protocol (a shipped preset) into a run
folder (see :mod:`coadapt.experiment.run`); ``evaluate`` and ``render`` replay the greedy
policies of a run folder's checkpoints.
Each command imports what it runs inside its function (start-up time; see ``coadapt.cli``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from coadapt.cli.engine_options import (
    CONNECT_TIMEOUT,
    MAX_RETRIES,
    Address,
    ConnectTimeout,
    EngineName,
    GpusPerShard,
    JsonFlag,
    Loggers,
    MaxRetries,
    Overrides,
    Retries,
    RunOptions,
    preset_help,
    with_loggers,
)
from coadapt.cli.paths import checked_path
from coadapt.defaults import EVALUATION_EPISODES, GIF_FPS
from coadapt.errors import CoadaptError, UserError

if TYPE_CHECKING:
    import pandas as pd
    from rich.console import Console

    from coadapt.config.model import ExperimentConfig


def _positive(value: int | None, option: str, least: int = 1) -> None:
    if value is not None and value < least:
        raise UserError(f"{option} must be at least {least}, got {value}")


def preset_config(
    preset: str,
    *,
    seeds: int | None = None,
    episodes: int | None = None,
    malfunction_at: int | None = None,
    overrides: list[str] | None = None,
) -> ExperimentConfig:
    """A shipped preset with reproduce's overrides (``overrides``: ``--set key=value``, applied
    last); the malfunction must fall inside training."""
    from coadapt.config.load import apply_overrides
    from coadapt.config.model import validate
    from coadapt.config.presets import preset_text

    _positive(seeds, "--seeds")
    _positive(episodes, "--episodes")
    _positive(malfunction_at, "--malfunction-at", 0)
    data: dict[str, Any] = tomllib.loads(preset_text(preset))
    if seeds is not None:
        data["seeds"] = seeds
    if episodes is not None:
        data["episodes"] = episodes
    if malfunction_at is not None:
        if not data.get("malfunctions"):
            raise UserError(
                f"preset {preset!r} schedules no malfunction to move; drop --malfunction-at"
            )
        for spec in data["malfunctions"]:
            spec["episode"] = malfunction_at
    data = apply_overrides(data, overrides)
    # The config's own validation refuses a malfunction past the end of training.
    try:
        return validate(data)
    except CoadaptError as exc:
        if malfunction_at is not None and ".episode:" in str(exc):
            raise UserError(f"--malfunction-at {malfunction_at}: {exc}") from None
        raise


def _console() -> Console:
    from rich.console import Console

    console = Console(highlight=False)
    if not console.is_terminal:
        console.width = 160  # a log file: keep table rows on one line
    return console


def _rich_frame(frame: pd.DataFrame, title: str, index_name: str | None = None) -> Any:
    """A DataFrame of strings (index first) as a rich Table."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    table.add_column(index_name or str(frame.index.name or ""), justify="left")
    for column in frame.columns:
        table.add_column(str(column), justify="right")
    for index, row in frame.iterrows():
        table.add_row(str(index), *(str(v) for v in row))
    return table


def fitting_tables(frame: pd.DataFrame, title: str, console: Console) -> list[Any]:
    """``frame`` as one rich table, or as one per phase (its ``"<Phase>: ..."`` columns) where
    one is wider than the terminal: a wrapped table cannot be read."""
    from rich.measure import Measurement

    whole = _rich_frame(frame, title)
    unbounded = console.options.update_width(10**6)
    if Measurement.get(console, unbounded, whole).maximum <= console.width:
        return [whole]
    phases = list(dict.fromkeys(str(c).split(":")[0] for c in frame.columns))
    return [
        _rich_frame(frame[[c for c in frame.columns if str(c).startswith(f"{phase}:")]],
                    f"{title}, {phase.lower()} the malfunction" if i == 0 else
                    f"{phase} the malfunction")
        for i, phase in enumerate(phases)
    ]  # fmt: skip


def print_summary(out: Path, console: Console | None = None) -> None:
    """Table I, the verdicts against the paper (both from analysis.json) and where the outputs
    are."""
    from coadapt.report.analysis import read_analysis
    from coadapt.report.tables import format_table_one

    console = console if console is not None else _console()
    analysis = read_analysis(out)
    title = "Table I: average greedy test reward (mean ± 95% CI over runs)"
    for table in fitting_tables(format_table_one(analysis.table, "t"), title, console):
        console.print(table)
    for verdict in analysis.verdicts:
        console.print(f"[bold]{verdict.verdict:>11}[/bold]  {verdict.claim}")
    console.print(
        f"Outputs in {out}: report.html, table.csv, table.md, metrics.parquet, figures/, "
        "config.toml, checkpoints/"
    )


def print_json_summary(out: Path) -> None:
    """``--json``: Table I's rows and the verdicts (from analysis.json) as one JSON object on
    stdout (a missing value is null)."""
    import json

    from coadapt.report.analysis import read_analysis

    analysis = read_analysis(out)
    verdicts = [
        {"claim": v.claim, "verdict": v.verdict, "holds": v.holds, "evidence": v.evidence}
        for v in analysis.verdicts
    ]
    result = {"out": str(out), "table": json_records(analysis.table), "verdicts": verdicts}
    typer.echo(json.dumps(result, indent=2))


def json_records(frame: pd.DataFrame) -> list[dict[str, Any]]:
    """``frame``'s rows for ``--json``: a missing value (NaN) is null, as JSON has no NaN."""
    return frame.astype(object).where(frame.notna(), None).to_dict(orient="records")


def run_and_report(
    config: ExperimentConfig, out: Path, options: RunOptions, *, as_json: bool = False
) -> None:
    """Run ``config`` into ``out`` as ``options`` say (default engine: local processes), then
    print the summary (``as_json``: as one JSON object)."""
    from coadapt.experiment.run import run_experiment
    from coadapt.runtime.engines import check_engine_options

    runner = None
    if options.named_engine:
        runner = options.make_engine()
    else:  # run_experiment builds the local engine itself; its options are checked here
        check_engine_options(options.gpus_per_shard, options.max_retries, options.connect_timeout)
    run_experiment(
        config,
        out,
        resume=options.resume,
        force=options.force,
        workers=options.workers,
        engine=runner,
        retries=options.retries,
    )
    if as_json:
        print_json_summary(out)
    else:
        print_summary(out)


def reproduce(
    preset: Annotated[
        str, typer.Option(metavar="NAME", help=preset_help("A shipped preset"))
    ] = "paper",
    out: Annotated[
        Path | None, typer.Option(help="Run folder (default: runs/<preset>).", parser=checked_path)
    ] = None,
    set_: Overrides = None,
    seeds: Annotated[int | None, typer.Option(help="Number of seeds (runs).")] = None,
    episodes: Annotated[int | None, typer.Option(help="Training episodes per run.")] = None,
    malfunction_at: Annotated[
        int | None, typer.Option("--malfunction-at", help="Episode of the malfunction.")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --out from its checkpoints.")
    ] = False,
    force: Annotated[
        bool, typer.Option("--force", help="Replace the run in --out (start over).")
    ] = False,
    workers: Annotated[
        int | None, typer.Option(help="Processes (default: one per CPU core).")
    ] = None,
    engine: EngineName = "local",
    address: Address = None,
    gpus_per_shard: GpusPerShard = 0.0,
    max_retries: MaxRetries = MAX_RETRIES,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT,
    retries: Retries = 0,
    logger: Loggers = None,
    as_json: JsonFlag = False,
) -> None:
    """Reproduce the paper: VDN vs CA-VDN, the green robot immobile mid-training.

    Writes config.toml, metrics.parquet, Table I, figures, report.html and checkpoints to --out.
    """
    config = preset_config(
        preset, seeds=seeds, episodes=episodes, malfunction_at=malfunction_at, overrides=set_
    )
    config = with_loggers(config, logger)
    target = out if out is not None else Path("runs") / preset
    options = RunOptions(
        resume=resume, force=force, workers=workers, engine=engine, address=address,
        gpus_per_shard=gpus_per_shard, max_retries=max_retries,
        connect_timeout=connect_timeout, retries=retries,
    )  # fmt: skip
    run_and_report(config, target, options, as_json=as_json)


def evaluate(
    run_dir: Annotated[
        Path,
        typer.Argument(help="A run folder (the --out of reproduce/train).", parser=checked_path),
    ],
    episodes: Annotated[
        int, typer.Option(help="Greedy episodes per seed (1 to 10,000).")
    ] = EVALUATION_EPISODES,
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            help="Evaluate this checkpoint file instead of the final ones.", parser=checked_path
        ),
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Re-evaluate the final (or a given) checkpoint with more greedy episodes.

    Mean ± 95% CI over seeds per agent, under the malfunction in force at the checkpoint.

    Writes RUN_DIR/evaluation.csv.
    """
    import pandas as pd

    from coadapt.evaluation.evaluate import evaluate_run
    from coadapt.report.format import format_interval
    from coadapt.report.names import agent_name, algorithm_name

    frame = evaluate_run(run_dir, episodes=episodes, checkpoint=checkpoint)
    if as_json:
        import json

        result = {"run": str(run_dir), "evaluation": json_records(frame)}
        typer.echo(json.dumps(result, indent=2, default=str))
        return
    console = _console()
    wide: dict[str, list[str]] = {}
    agents = list(dict.fromkeys(frame["agent"]))
    for algorithm, part in frame.groupby("algorithm", sort=False):
        by_agent = part.set_index("agent")
        wide[f"{algorithm_name(str(algorithm))} (n={int(part['n'].iloc[0])})"] = [
            format_interval(
                float(by_agent.loc[a, "mean"]),
                float(by_agent.loc[a, "ci95_low"]),
                float(by_agent.loc[a, "ci95_high"]),
                style="pm",
            )
            for a in agents
        ]
    shown = pd.DataFrame(wide, index=pd.Index([agent_name(a) for a in agents], name="Agent"))
    first = frame.iloc[0]
    console.print(
        _rich_frame(
            shown,
            f"Greedy evaluation: {episodes} episodes per seed, checkpoint at episode "
            f"{int(first['checkpoint_episode'])}, malfunctions: {first['malfunctions']}",
        )
    )
    if bool(frame["deterministic"].all()):
        console.print(
            "The environment and the greedy policies are deterministic here (no erratic "
            "malfunction): every episode of a seed is the same, so the interval is the spread "
            "across seeds and more --episodes change nothing."
        )
    console.print(f"Wrote {Path(run_dir) / 'evaluation.csv'}")


def render(
    run_dir: Annotated[
        Path,
        typer.Argument(help="A run folder (the --out of reproduce/train).", parser=checked_path),
    ],
    algorithm: Annotated[str, typer.Option(help="Algorithm of the run to show.")] = "ca-vdn",
    seed: Annotated[int | None, typer.Option(help="Seed (default: the run's first).")] = None,
    when: Annotated[
        Literal["before", "after"],
        typer.Option(
            case_sensitive=False,
            help="before: the policy at the malfunction episode, healthy world; after: the "
            "final policy with the malfunction.",
        ),
    ] = "after",
    gif: Annotated[
        Path | None,
        typer.Option(
            help="GIF to write (default: RUN_DIR/<algorithm>-seed<k>-<when>.gif).",
            parser=checked_path,
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing GIF.")] = False,
    fps: Annotated[int, typer.Option(help="Frames per second.")] = GIF_FPS,
) -> None:
    """Write an animated GIF of one greedy episode of a trained policy."""
    from coadapt.evaluation.evaluate import render_episode
    from coadapt.store.provenance import read_run_config

    config = read_run_config(run_dir)
    chosen = seed if seed is not None else config.seed_list[0]
    console = _console()
    result = render_episode(
        run_dir,
        algorithm.lower(),
        chosen,
        when.lower(),
        gif,
        force=force,
        fps=fps,
        log=lambda text: console.print(text),
    )
    returns = ", ".join(f"{label} {value:+.0f}" for label, value in result.returns.items())
    console.print(
        f"Wrote {result.path}: {result.frames} frames of {algorithm} seed {chosen} ({when}: "
        f"parameters after {result.episodes_done} episodes; malfunctions: "
        f"{result.malfunctions}). Returns: {returns}; team {sum(result.returns.values()):+.0f}."
    )
    for agent, seen in result.broken.items():
        console.print(
            f"{agent} (malfunctioning) changed cell in {seen['moves']} step(s) and ends the "
            f"episode {'on' if seen['on_resource'] else 'off'} a resource"
        )


def register(app: typer.Typer) -> None:
    app.command("reproduce")(reproduce)
    app.command("evaluate")(evaluate)
    app.command("render")(render)
