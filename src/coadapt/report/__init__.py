"""The report layer: statistics, the paper's Table I, its claims and figures (the HTML pages are
:mod:`coadapt.pages`).

Everything here works on the trainer's long-format metrics DataFrame (one row per
``(algorithm, seed, episode, agent)``; see :func:`coadapt.report.tables.validate_metrics`).
The submodules import lazily (``from coadapt.report import table_one`` loads pandas and scipy,
``learning_curves`` loads matplotlib) so that ``import coadapt.report`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "Verdict",
    "detection_figure",
    "learning_curves",
    "mean_ci",
    "paper_table_one",
    "save_figure",
    "table_bar_chart",
    "table_one",
    "verdicts_vs_paper",
    "write_table",
]

_LAZY = {
    "mean_ci": "coadapt.report.stats",
    "table_one": "coadapt.report.tables",
    "write_table": "coadapt.report.tables",
    "paper_table_one": "coadapt.report.tables",
    "learning_curves": "coadapt.report.figures",
    "detection_figure": "coadapt.report.figures",
    "table_bar_chart": "coadapt.report.figures",
    "save_figure": "coadapt.report.figures",
    "verdicts_vs_paper": "coadapt.report.claims",
    "Verdict": "coadapt.report.analysis",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'coadapt.report' has no attribute {name!r}")
