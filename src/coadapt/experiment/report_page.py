"""A run folder's ``report.html``, assembled from its config, analysis and figures
(:func:`write_run_report`); the page's layout is :mod:`coadapt.pages.run_report`'s.

This sits above the pages layer because it reads the run's config: the trigger's and the
learner's settings that the page states, and where the config departs from the paper.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from coadapt.config.bridge import host_schedule
from coadapt.config.model import ExperimentConfig
from coadapt.config.paper import paper_departures
from coadapt.env.malfunctions import describe
from coadapt.pages.definitions import drop_definition, training_definitions
from coadapt.pages.html import Block, Image, Paragraph, Section, build_report
from coadapt.pages.run_report import (
    Source,
    _more_statistics,
    definitions_block,
    discussion,
    gif_section,
    machine_info,
    reproduction_sections,
)
from coadapt.report.analysis import Analysis
from coadapt.report.figures import SMOOTH
from coadapt.report.names import algorithm_name
from coadapt.report.tables import paper_table_one


def write_run_report(
    path: str | os.PathLike[str],
    analysis: Analysis,
    config: ExperimentConfig,
    *,
    figures: Mapping[str, tuple[str, Source]],
    gifs: Mapping[str, tuple[str, Source]],
    config_toml: str,
    run_time_s: float | None,
    facts: Mapping[str, str],
    command: str | None,
) -> Path:
    """The run folder's ``report.html``, from its analysis and figures.

    ``figures`` maps a figure's stem (``outputs.figure_stems``) to its caption and image;
    ``gifs`` maps ``before``/``after`` to a caption and a GIF file.
    """
    paper = paper_table_one()
    split = analysis.malfunction_episode
    extra, definitions = _more_statistics(analysis)
    shown = {c: image for stem, (c, image) in figures.items() if stem.startswith("curves-")}
    if "table" in figures:
        shown[figures["table"][0]] = figures["table"][1]
    sections = reproduction_sections(
        table=analysis.table,
        figures=shown,
        verdicts=analysis.verdicts,
        detections=analysis.detections,
        detection_plot=figures["detections"][1] if "detections" in figures else None,
        extra_tables=extra,
        definitions=definitions,
        more=run_sections(config, figures, gifs),
        command=command,
        config_toml=config_toml,
        run_time_s=run_time_s,
        machine=machine_info(facts),
        discussion=discussion(
            analysis.table,
            analysis.optimum,
            config.algorithms,
            config.seeds,
            config.episodes,
            paper,
            analysis.window,
        ),
        paper=paper,
        departures=paper_departures(config),
    )
    subtitle = (
        f"{', '.join(algorithm_name(a) for a in config.algorithms)}; {config.seeds} seeds × "
        f"{config.episodes:,} episodes; malfunction: {describe(host_schedule(config).at_end())}"
        + (f" from episode {split:,}" if split is not None else "")
    )
    return build_report(
        Path(path),
        title=f"Collaborative Adaptation: {config.name}",
        sections=sections,
        subtitle=subtitle,
    )


def run_sections(
    config: ExperimentConfig,
    figures: Mapping[str, tuple[str, Source]],
    gifs: Mapping[str, tuple[str, Source]],
) -> list[Section]:
    """The per-seed test returns, the trigger's drop, loss and epsilon, and the GIFs."""
    trigger = config.trigger
    texts = {
        "seeds": (
            "Greedy test return per seed",
            "Every run's greedy test return (epsilon 0, every "
            f"{config.evaluation.test_every} episodes): the team's (the agents' sum) and each "
            "agent's, with the team's exact optimum before and after the malfunction.",
        ),
        "trigger-drop": (
            "The trigger's windowed drop",
            drop_definition(trigger.window, trigger.reference_window, trigger.threshold, trigger.z)
            + f" Agents whose drop also exceeds {trigger.name_fraction:g} × the threshold are "
            "named with it.",
        ),
        "training": ("Loss and exploration", None),
    }
    sections = []
    for stem, (title, text) in texts.items():
        if stem not in figures:
            continue
        caption, image = figures[stem]
        blocks: list[Block] = [Paragraph(text)] if text else []
        blocks.append(Image(image, caption=caption))
        if stem == "training":
            learning = config.learning
            items = training_definitions(
                learning.loss, learning.updates_per_episode, learning.batch_size, SMOOTH
            )
            blocks.append(definitions_block(items))
        sections.append(Section(title, blocks))
    sections.append(gif_section(gifs))
    return sections
