"""The report layer: statistics, the paper's Table I, figures and the self-contained HTML report.

Everything here works on the trainer's long-format metrics DataFrame (one row per
``(algorithm, seed, episode, agent)``; see :func:`coadapt.report.tables.validate_metrics`).
The submodules import lazily (``from coadapt.report import table_one`` loads pandas and scipy,
``learning_curves`` loads matplotlib) so that ``import coadapt.report`` stays cheap.
"""

from __future__ import annotations

import importlib
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = [
    "Verdict",
    "atomic_write_bytes",
    "atomic_write_text",
    "build_report",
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
    "build_report": "coadapt.report.html",
    "verdicts_vs_paper": "coadapt.report.html",
    "Verdict": "coadapt.report.html",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'coadapt.report' has no attribute {name!r}")


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: a temp file in the same folder, then ``os.replace``.

    A reader never sees a half-written file; a crash leaves either the old file or none.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        # mkstemp creates the file 0600; give it the mode a plain open() would have.
        os.chmod(tmp_name, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        # Never leave the temp file behind, whatever went wrong.
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))
