"""A run's analysis as plain frames, saved once beside ``table.csv`` as ``analysis.json``.

:mod:`coadapt.evaluation.run_analysis` computes it when a run's outputs are written (Table I, the
per-run scores, the schedule-aware detections, recovery, the robust statistics, the exact
optimum and the verdicts); the run report, the sweep report and the CLI summary only read it,
so their numbers agree.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from coadapt.errors import UserError
from coadapt.io import atomic_write_text


@dataclass(frozen=True)
class Verdict:
    """One claim of the paper, checked: ``holds`` is True/False, or None if it cannot be told."""

    claim: str
    holds: bool | None
    evidence: str
    numbers: Mapping[str, float] = field(default_factory=dict)
    #: False: the run cannot test the claim (too short an after phase); ``evidence`` says why.
    judged: bool = True
    #: True for a claim about the learned strategy at the end of training, which a run judges
    #: only when its after phase is long enough (``evaluation.min_after_episodes``).
    at_end: bool = False

    @property
    def verdict(self) -> str:
        if not self.judged:
            return "not judged"
        return {True: "yes", False: "no", None: "cannot tell"}[self.holds]


ANALYSIS_FILE = "analysis.json"
ANALYSIS_VERSION = 2
#: The frames of an analysis, in file order.
FRAMES = (
    "table",
    "scores",
    "detections",
    "recovery",
    "recovery_summary",
    "robust",
    "objectives",
)


@dataclass
class Analysis:
    """Everything the reports say about one run folder, computed once.

    ``malfunction_episode`` splits Table I (None: no malfunction during training, the split is
    then the end of training); ``window`` is Table I's W; ``optimum`` is the exact solver's
    ``{"before": {label: return}, "after": ...}`` or None; ``robust`` and ``recovery*`` are
    empty when there are too few runs or points for them. ``objectives`` has one row per
    relational network a run trained under after a firing acted (its own objective, judged
    against the exact optimum under those weights; empty when no firing acted).
    """

    window: int
    malfunction_episode: int | None
    bootstrap_reps: int
    optimum: dict[str, dict[str, float]] | None
    table: pd.DataFrame
    scores: pd.DataFrame
    detections: pd.DataFrame
    recovery: pd.DataFrame
    recovery_summary: pd.DataFrame
    robust: pd.DataFrame
    objectives: pd.DataFrame = field(default_factory=pd.DataFrame)
    verdicts: list[Verdict] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "version": ANALYSIS_VERSION,
            "window": self.window,
            "malfunction_episode": self.malfunction_episode,
            "bootstrap_reps": self.bootstrap_reps,
            "optimum": self.optimum,
            "table_attrs": {k: _plain(v) for k, v in self.table.attrs.items()},
        }
        for name in FRAMES:
            frame: pd.DataFrame = getattr(self, name)
            data[name] = {
                "columns": list(map(str, frame.columns)),
                "rows": [[_plain(v) for v in row] for row in frame.itertuples(index=False)],
            }
        data["verdicts"] = [
            {"claim": v.claim, "holds": v.holds, "evidence": v.evidence,
             "numbers": {k: _plain(x) for k, x in v.numbers.items()}, "judged": v.judged,
             "at_end": v.at_end}
            for v in self.verdicts
        ]  # fmt: skip
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Analysis:
        frames = {
            name: pd.DataFrame(
                [[_restore(v) for v in row] for row in data[name]["rows"]],
                columns=data[name]["columns"],
            )
            for name in FRAMES
        }
        frames["table"].attrs.update(data.get("table_attrs", {}))
        return cls(
            window=int(data["window"]),
            malfunction_episode=data["malfunction_episode"],
            bootstrap_reps=int(data["bootstrap_reps"]),
            optimum=data["optimum"],
            verdicts=[
                Verdict(
                    v["claim"],
                    v["holds"],
                    v["evidence"],
                    {k: _restore(x) for k, x in v["numbers"].items()},
                    bool(v.get("judged", True)),
                    bool(v.get("at_end", False)),
                )
                for v in data["verdicts"]
            ],  # fmt: skip
            **frames,
        )


def _plain(value: Any) -> Any:
    """A JSON-safe value: NaN and infinities as strings, numpy scalars as Python's."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # "nan", "inf", "-inf"
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _restore(value: Any) -> Any:
    if isinstance(value, str) and value in ("nan", "inf", "-inf"):
        return float(value)
    return value


def write_analysis(folder: str | os.PathLike[str], analysis: Analysis) -> Path:
    text = json.dumps(analysis.to_json(), indent=1, allow_nan=False) + "\n"
    return atomic_write_text(Path(folder) / ANALYSIS_FILE, text)


def read_analysis(folder: str | os.PathLike[str], *, fix: str | None = None) -> Analysis:
    """The analysis of a run folder; a missing or foreign file is one clear error, ending in
    ``fix`` where given (default: rewrite the run's outputs with ``coadapt train ...
    --resume``)."""
    path = Path(folder) / ANALYSIS_FILE
    if not path.is_file():
        raise UserError(
            f"{str(folder)!r} has no {ANALYSIS_FILE}; "
            + (
                fix
                or "rewrite its outputs with `coadapt train --config <its config.toml> --out "
                "<it> --resume`"
            )
        )
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise ValueError(f"a JSON {type(data).__name__}, not an object")
        if data.get("version") != ANALYSIS_VERSION:
            raise ValueError(f"version {data.get('version')!r}")
        return Analysis.from_json(data)
    except (ValueError, KeyError, TypeError) as exc:
        raise UserError(
            f"{str(path)!r} is not a coadapt analysis ({exc}); "
            + (fix or "rewrite the run's outputs with --resume")
        ) from None
