"""Every output of a run folder, written from a run's :class:`~.shards.Results`.

A run folder holds::

    config.toml       the fully resolved config (provenance in a comment header)
    metrics.parquet   one row per (algorithm, seed, episode, agent)  (Results.to_frame())
    table.csv/.md     Table I (paper, "Results & Discussion") plus the exact optimum's rows
    analysis.json     the run's analysis (experiment.analysis), read by every report
    figures/          learning curves per algorithm pair, trigger detections, Table I bars
    report.html       one self-contained page: table, figures, verdicts vs the paper, run facts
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

from coadapt.config.bridge import host_schedule
from coadapt.config.model import ExperimentConfig
from coadapt.config.paper import paper_departures
from coadapt.env.malfunctions import describe
from coadapt.errors import UserError
from coadapt.evaluation.run_analysis import analyse
from coadapt.io import atomic_write_text, write_parquet
from coadapt.pages.run_report import write_run_report
from coadapt.relations import RelationalNetwork
from coadapt.report.analysis import write_analysis
from coadapt.report.figures import detection_figure, learning_curves, save_figure, table_bar_chart
from coadapt.report.names import algorithm_name, algorithm_pairs
from coadapt.report.tables import paper_table_one, write_table
from coadapt.runtime.jobs import SINGLE_THREAD_XLA, shard_name
from coadapt.store.checkpoints import existing_shards, load_checkpoint, read_meta, snapshot_path
from coadapt.store.metrics import AlgorithmResult, Results
from coadapt.store.provenance import (
    config_text,
    git_revision,
    machine_provenance,
    package_version,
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
    stems = ["curves-" + "-".join(pair) for pair in algorithm_pairs(config.algorithms)]
    for stem in [*stems, "detections", "table"]:
        files += [out / "figures" / f"{stem}.{fmt}" for fmt in FIGURE_FORMATS]
    boundaries = {m.episode for m in config.malfunctions if 0 < m.episode < config.episodes}
    for job in jobs:
        if job.checkpoint is not None:
            checkpoint = Path(job.checkpoint)
            files += [checkpoint, *(snapshot_path(checkpoint, b) for b in sorted(boundaries))]
    if config.run.loggers:
        files.append(out / "tracking")  # a tree: the manifest owns all it holds
    return files


def final_network(results: Results, algorithm: str) -> tuple[Any, int, int]:
    """The relational network in force at the last episode in most seeds: (net, seeds, of)."""
    weights = np.asarray(results.algorithms[algorithm].metrics["relation_weights"][-1])
    flat = weights.reshape(weights.shape[0], -1)
    unique, counts = np.unique(flat, axis=0, return_counts=True)
    best = int(np.argmax(counts))
    n = weights.shape[-1]
    return RelationalNetwork.from_matrix(unique[best].reshape(n, n)), int(counts[best]), len(flat)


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
    split = analysis.malfunction_episode

    figures_dir = out / "figures"
    figures: dict[str, str | os.PathLike[str]] = {}
    for pair in algorithm_pairs(config.algorithms):
        nets = {}
        notes = []
        for algorithm in pair:
            net, count, of = final_network(results, algorithm)
            nets[algorithm] = net
            notes.append(f"{algorithm_name(algorithm)}: in {count} of {of} seeds")
        fig = learning_curves(
            frame,
            algorithms=pair,
            malfunction_episode=split,
            optimum=analysis.optimum,
            relations=nets,
        )
        paths = save_figure(fig, figures_dir, "curves-" + "-".join(pair))
        figures[
            f"Learning curves, {' | '.join(algorithm_name(a) for a in pair)}: training reward "
            "(band: mean ± 95% CI over seeds, smoothed over 50 episodes) and greedy test reward "
            "(lines); dashed: the exact optimum per agent; dotted: the malfunction; inset: the "
            f"relational network at the end of training ({'; '.join(notes)})"
        ] = paths["png"]
    fig = detection_figure(analysis.detections, split, algorithms=list(config.algorithms))
    detection_paths = save_figure(fig, figures_dir, "detections")
    fig = table_bar_chart(analysis.table)
    figures["Table I as bars (95% CI; dashed: the exact optimum)"] = save_figure(
        fig, figures_dir, "table"
    )["png"]

    facts = {"coadapt": package_version()}
    revision = git_revision()
    if revision:
        facts["git revision"] = revision
    facts.update(machine_provenance())
    facts["workers' XLA_FLAGS"] = SINGLE_THREAD_XLA
    facts.update(run_info or {})
    write_run_report(
        out / "report.html",
        analysis,
        name=config.name,
        algorithms=config.algorithms,
        seeds=config.seeds,
        episodes=config.episodes,
        malfunction=describe(host_schedule(config).at_end()),
        figures=figures,
        detection_plot=detection_paths["png"].read_bytes(),
        config_toml=toml_text,
        run_time_s=results.wall_seconds if math.isfinite(results.wall_seconds) else None,
        facts=facts,
        departures=paper_departures(config),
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
