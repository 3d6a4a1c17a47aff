"""Every output of a run folder, written from a run's :class:`~.shards.Results`.

A run folder holds::

    config.toml       the fully resolved config (provenance in a comment header)
    metrics.parquet   one row per (algorithm, seed, episode, agent)  (Results.to_frame())
    table.csv/.md     Table I (paper, "Results & Discussion") plus the exact optimum's rows
    analysis.json     the run's analysis (experiment.analysis), read by every report
    figures/          learning curves per algorithm pair, trigger detections, Table I bars,
                      per-seed test returns, the trigger's drop, loss and epsilon, and a GIF
                      of one greedy episode before and after the malfunction
    report.html       one self-contained page: table, figures, verdicts vs the paper, run facts
                      (:func:`rebuild_report` writes it again from the folder)
    checkpoints/      one .npz per (algorithm, seed shard), rewritten after every chunk, and
                      the shard's online parameters at the malfunction episode
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from coadapt.adapt.trigger import MalfunctionTrigger
from coadapt.config.bridge import host_schedule
from coadapt.config.model import ExperimentConfig
from coadapt.errors import UserError
from coadapt.evaluation.drops import trigger_drops
from coadapt.evaluation.evaluate import render_episode
from coadapt.evaluation.run_analysis import analyse
from coadapt.experiment.report_page import write_run_report
from coadapt.io import atomic_write_text, folder_holder, write_parquet
from coadapt.relations import RelationalNetwork
from coadapt.report.analysis import Analysis, read_analysis, write_analysis
from coadapt.report.figures import (
    SMOOTH,
    detection_figure,
    learning_curves,
    save_figure,
    table_bar_chart,
)
from coadapt.report.names import algorithm_name, algorithm_pairs
from coadapt.report.run_figures import drop_figure, seed_panels, training_curves
from coadapt.report.tables import paper_table_one, write_table
from coadapt.runtime.jobs import SINGLE_THREAD_XLA, shard_name
from coadapt.store.checkpoints import existing_shards, load_checkpoint, read_meta, snapshot_path
from coadapt.store.metrics import AlgorithmResult, Results
from coadapt.store.provenance import (
    config_text,
    git_revision,
    machine_provenance,
    package_version,
    read_provenance,
    read_run_config,
)

#: Files and folders of a run folder that a run writes (and --force replaces).
OUTPUT_FILES = (
    "config.toml",
    "metrics.parquet",
    "table.csv",
    "table.md",
    "analysis.json",
    "report.html",
    "evaluation.csv",
)
OUTPUT_DIRS = ("checkpoints", "figures")
#: The formats of every figure (report.figures.save_figure's default).
FIGURE_FORMATS = ("png", "svg")


def run_files(out: Path, config: ExperimentConfig, jobs: Sequence[Any]) -> list[Path]:
    """Every file a run of ``config`` writes into ``out`` (its manifest, for ``--force``):
    the outputs, the figures, and each job's checkpoint with its malfunction snapshots."""
    files = [out / name for name in OUTPUT_FILES]
    for stem in figure_stems(config):
        files += [out / "figures" / f"{stem}.{fmt}" for fmt in FIGURE_FORMATS]
    if any(job.checkpoint is not None for job in jobs):
        files += list(gif_paths(out, config).values())  # drawn from the checkpoints
    boundaries = {m.episode for m in config.malfunctions if 0 < m.episode < config.episodes}
    for job in jobs:
        if job.checkpoint is not None:
            checkpoint = Path(job.checkpoint)
            files += [checkpoint, *(snapshot_path(checkpoint, b) for b in sorted(boundaries))]
    if config.run.loggers:
        files.append(out / "tracking")  # a tree: the manifest owns all it holds
    return files


def figure_stems(config: ExperimentConfig) -> list[str]:
    """The stems of the figures a run of ``config`` writes (``figures/<stem>.png``, ``.svg``)."""
    stems = ["curves-" + "-".join(pair) for pair in algorithm_pairs(config.algorithms)]
    stems += ["detections", "table", "seeds", "training"]
    return stems + (["trigger-drop"] if _adaptive(config) else [])


def _adaptive(config: ExperimentConfig) -> list[str]:
    return [a for a in config.algorithms if a.startswith("ca-")]


def gif_episode(config: ExperimentConfig) -> tuple[str, int]:
    """The run the report animates: the first CA- algorithm's (else the first's) first seed."""
    return ([*_adaptive(config), *config.algorithms][0], config.seed_list[0])


def gif_paths(out: Path, config: ExperimentConfig) -> dict[str, Path]:
    """``figures/episode-<algorithm>-seed<k>-<when>.gif``: ``before`` (where a malfunction
    falls during training) and ``after``."""
    algorithm, seed = gif_episode(config)
    split = host_schedule(config).first_malfunction()
    whens = ["before", "after"] if split is not None else ["after"]
    return {w: out / "figures" / f"episode-{algorithm}-seed{seed}-{w}.gif" for w in whens}


def write_episode_gifs(out: Path, config: ExperimentConfig) -> None:
    """Draw :func:`gif_paths` from the run's checkpoints (``coadapt render``), those whose
    parameters are there: nothing is retrained."""
    algorithm, seed = gif_episode(config)
    shards = existing_shards(out / "checkpoints", algorithm)
    shard = next((p for (a, b), p in shards.items() if a <= seed <= b), None)
    split = host_schedule(config).first_malfunction()
    for when, target in gif_paths(out, config).items():
        source = shard if when == "after" or shard is None else snapshot_path(shard, split or 0)
        if source is not None and source.is_file():
            render_episode(out, algorithm, seed, when, target, force=True)


def episode_gifs(out: Path, config: ExperimentConfig) -> dict[str, tuple[str, Path]]:
    """The run folder's episode GIFs, with their captions: ``{when: (caption, path)}``."""
    algorithm, seed = gif_episode(config)
    shown = {
        "before": "the parameters at the malfunction episode, in the healthy world",
        "after": "the final parameters, with the malfunction",
    }
    return {
        when: (
            f"{algorithm_name(algorithm)}, seed {seed}: greedy evaluation episode 0 with "
            f"{shown[when]} (as `coadapt render` draws it)",
            path,
        )
        for when, path in gif_paths(out, config).items()
        if path.is_file()
    }


def final_network(frame: pd.DataFrame, algorithm: str) -> tuple[Any, int, int]:
    """The relational network in force at the last episode in most seeds: (net, seeds, of)."""
    runs = frame[(frame["algorithm"] == algorithm) & (frame["episode"] == frame["episode"].max())]
    order = runs["agent"].str.removeprefix("agent_").astype(int)
    rows = runs.assign(k=order).sort_values(["seed", "k"])
    n = int(order.max()) + 1
    flat = np.stack(rows["relation_row"].to_list()).reshape(-1, n * n)
    unique, counts = np.unique(flat, axis=0, return_counts=True)
    best = int(np.argmax(counts))
    return RelationalNetwork.from_matrix(unique[best].reshape(n, n)), int(counts[best]), len(flat)


def report_figures(
    frame: pd.DataFrame, config: ExperimentConfig, analysis: Analysis
) -> dict[str, tuple[str, Figure]]:
    """The run report's figures by stem (:func:`figure_stems`): ``{stem: (caption, figure)}``."""
    split = analysis.malfunction_episode
    figures = {}
    for pair in algorithm_pairs(config.algorithms):
        found = {algorithm: final_network(frame, algorithm) for algorithm in pair}
        notes = "; ".join(
            f"{algorithm_name(a)}: in {c} of {of} seeds" for a, (_, c, of) in found.items()
        )
        nets = {a: net for a, (net, _, _) in found.items()}
        figures["curves-" + "-".join(pair)] = (
            f"Learning curves, {' | '.join(algorithm_name(a) for a in pair)}: training reward "
            f"(band: mean ± 95% CI over seeds, smoothed over {SMOOTH} episodes) and greedy test "
            "reward (lines); dashed: the exact optimum per agent; dotted: the malfunction; inset: "
            f"the relational network at the end of training ({notes})",
            learning_curves(frame, pair, split, analysis.optimum, nets),
        )
    figures["detections"] = (
        "Trigger firings per seed (circles: detections, crosses: false alarms; colour: the "
        "agent named)",
        detection_figure(analysis.detections, split, algorithms=list(config.algorithms)),
    )
    figures["table"] = (
        "Table I as bars (95% CI; dashed: the exact optimum)",
        table_bar_chart(analysis.table),
    )
    figures["seeds"] = (
        "Greedy test return per seed (thick: the team; thin: each agent; dashed: the team's "
        "exact optimum; dotted: the malfunction)",
        seed_panels(frame, config.algorithms, split, analysis.optimum),
    )
    figures["training"] = (
        "TD loss (log scale where positive) and epsilon per algorithm, mean over seeds; "
        "dotted: the malfunction",
        training_curves(frame, config.algorithms, split),
    )
    adaptive = _adaptive(config)
    if adaptive:
        figures["trigger-drop"] = _drop_figure(frame, config, analysis, adaptive)
    return figures


def _drop_figure(
    frame: pd.DataFrame, config: ExperimentConfig, analysis: Analysis, algorithms: list[str]
) -> tuple[str, Figure]:
    trigger = MalfunctionTrigger.of(config.trigger)
    drops = trigger_drops(frame[frame["algorithm"].isin(algorithms)], trigger)
    source = (
        "as the trigger logged it (blank until its ring of armed episodes is full)"
        if trigger.mode == "detect"
        else f"recomputed from the training returns with the trigger's own statistic (this "
        f"run's trigger is in {trigger.mode!r} mode and computes none), on the last "
        f"{trigger.buffer_length} episodes, arming and firings not replayed"
    )
    caption = (
        f"The windowed drop per agent and seed, {source}; dashed: the threshold; dotted: the "
        "naming threshold; solid green: detections, dash-dotted red: false alarms"
    )
    figure = drop_figure(
        drops,
        trigger.threshold,
        name_threshold=trigger.name_fraction * trigger.threshold,
        detections=analysis.detections,
        malfunction_episode=analysis.malfunction_episode,
    )
    return caption, figure


def run_facts(run_info: Mapping[str, str] | None) -> dict[str, str]:
    """The "Run" section's facts of a run written now: versions, machine, ``run_info``."""
    facts = {"coadapt": package_version()}
    revision = git_revision()
    if revision:
        facts["git revision"] = revision
    facts.update(machine_provenance())
    facts["workers' XLA_FLAGS"] = SINGLE_THREAD_XLA
    facts.update(run_info or {})
    return facts


def write_outputs(
    results: Results,
    out_dir: str | os.PathLike[str],
    *,
    run_info: Mapping[str, str] | None = None,
) -> None:
    """Write config.toml, metrics.parquet, table.csv/.md, analysis.json, figures/ and
    report.html.

    ``run_info`` adds facts to the report's "Run" section (workers, resumed shards, ...).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = results.config
    toml_text = config_text(config)
    atomic_write_text(out / "config.toml", toml_text)
    frame = results.to_frame()
    write_parquet(out / "metrics.parquet", frame)

    analysis = analyse(frame, config)
    write_table(analysis.table, out, paper=paper_table_one())
    write_analysis(out, analysis)
    figures = {
        stem: (caption, save_figure(figure, out / "figures", stem)["png"])
        for stem, (caption, figure) in report_figures(frame, config, analysis).items()
    }
    write_episode_gifs(out, config)
    write_run_report(
        out / "report.html",
        analysis,
        config,
        figures=figures,
        gifs=episode_gifs(out, config),
        config_toml=toml_text,
        run_time_s=results.wall_seconds if math.isfinite(results.wall_seconds) else None,
        facts=run_facts(run_info),
        command=read_provenance(out).get("command"),
    )


def is_run_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a finished run's outputs (``config.toml``, ``metrics.parquet``)."""
    return (folder / "config.toml").is_file() and (folder / "metrics.parquet").is_file()


def rebuild_report(out_dir: str | os.PathLike[str], target: Path | None = None) -> Path:
    """Write a run folder's ``report.html`` (or ``target``) again from its files: the config,
    metrics, analysis and GIFs on disk (nothing is trained or drawn from checkpoints, and no
    other file is written). The run time is not stored, so it is left out."""
    out = Path(out_dir)
    holder = folder_holder(out)
    if holder is not None:
        raise UserError(
            f"{str(out)!r} is being written by PID {holder}; its report follows when it ends"
        )
    config = read_run_config(out)
    frame = pd.read_parquet(out / "metrics.parquet")
    analysis = read_analysis(out)
    header = read_provenance(out)
    facts = {"trained with": header.get("provenance", "not recorded")}
    facts["trained on"] = header.get("machine", "not recorded")
    facts["report"] = "rebuilt by `coadapt report` from the run folder (run time not stored)"
    return write_run_report(
        target if target is not None else out / "report.html",
        analysis,
        config,
        figures=report_figures(frame, config, analysis),
        gifs=episode_gifs(out, config),
        config_toml=(out / "config.toml").read_text(),
        run_time_s=None,
        facts=facts,
        command=header.get("command"),
    )


def results_from_checkpoints(out_dir: str | os.PathLike[str], config: ExperimentConfig) -> Results:
    """The results of a finished run, read back from its shard checkpoints (wall time NaN)."""
    results = Results(config=config, wall_seconds=math.nan)
    for algorithm in config.algorithms:
        paths = list(existing_shards(Path(out_dir) / "checkpoints", algorithm).values())
        if not paths:
            raise UserError(f"{str(out_dir)!r} has no checkpoints of {algorithm}")
        for meta in map(read_meta, paths):
            if int(meta["episodes_done"]) < config.episodes:
                raise UserError(
                    f"{algorithm} seeds {shard_name(meta['seeds'])} trained only "
                    f"{meta['episodes_done']} of {config.episodes} episodes; resume the run"
                )
        parts = sorted(map(load_checkpoint, paths), key=lambda part: part[0]["seeds"][0])
        seeds = [int(s) for meta, _, _ in parts for s in meta["seeds"]]
        metrics = {k: np.concatenate([m[k] for _, _, m in parts], axis=1) for k in parts[0][2]}
        results.algorithms[algorithm] = AlgorithmResult(algorithm, seeds, metrics)
    return results
