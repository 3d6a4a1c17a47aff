"""The paper's claims ("Results & Discussion", Table I), checked against a computed Table I.

:func:`verdicts_vs_paper` returns one :class:`~.analysis.Verdict` per claim: does the method come
near the optimum before the malfunction, are the two algorithms comparable there, does the
method recover after it, does it beat the baseline.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import pandas as pd

from coadapt.errors import UserError
from coadapt.report.analysis import Verdict
from coadapt.report.format import format_number
from coadapt.report.names import OPTIMAL, TEAM, algorithm_name, algorithm_pairs
from coadapt.report.tables import check_table, paper_table_one


def _cell(table: pd.DataFrame, algorithm: str, agent: str, phase: str) -> pd.Series | None:
    rows = table[
        (table["algorithm"] == algorithm) & (table["agent"] == agent) & (table["phase"] == phase)
    ]
    return None if rows.empty else rows.iloc[0]


def _labels(table: pd.DataFrame) -> list[str]:
    return [a for a in dict.fromkeys(map(str, table["agent"])) if a != TEAM]


def _optimum(
    table: pd.DataFrame, optimal: Mapping[str, Mapping[str, float]] | None, phase: str
) -> dict[str, float]:
    """``{agent: value}`` of the optimum in ``phase`` (team included when derivable)."""
    if optimal is not None:
        values = {str(k): float(v) for k, v in optimal.get(phase, {}).items()}
        labels = _labels(table)
        if TEAM not in values and labels and all(label in values for label in labels):
            values[TEAM] = sum(values[label] for label in labels)
        return values
    rows = table[(table["algorithm"] == OPTIMAL) & (table["phase"] == phase)]
    return {str(a): float(m) for a, m in zip(rows["agent"], rows["mean"], strict=True)}


def _fmt(value: float) -> str:
    return format_number(value, 2)


def _interval(row: pd.Series | None) -> tuple[float, float, float]:
    if row is None:
        return (math.nan, math.nan, math.nan)
    return (float(row["mean"]), float(row["ci95_low"]), float(row["ci95_high"]))


#: How close to the exact after-malfunction optimum a team's Table I score must come to count
#: as recovered: half a reward unit (greedy tests score whole numbers in the paper's world, so
#: a run's mean of 10 tests is within 0.5 of 20 only if most of them score 20).
AT_OPTIMUM = 0.5


def verdicts_vs_paper(
    table: pd.DataFrame,
    optimal: Mapping[str, Mapping[str, float]] | None = None,
    paper: pd.DataFrame | None = None,
    *,
    baseline: str = "vdn",
    method: str = "ca-vdn",
    margin: float = 1.5,
    recovery_fraction: float = 0.8,
    failed: Sequence[str] = (),
) -> list[Verdict]:
    """Check the paper's claims ("Results & Discussion", Table I) against ``table``.

    1. Before the malfunction both algorithms are near the optimum: every agent's mean within
       ``margin`` reward of its before-optimum (``optimal``, else the table's optimal rows).
    2. Before the malfunction they perform comparably: their team 95% CIs overlap.
    3. After it, ``method`` recovers and ``baseline`` does not. With an exact after-optimum,
       recovered means the team mean reaches it (within :data:`AT_OPTIMUM`: Table I's team at
       least 19.5 for the paper's 20); without one, it means reaching ``ref - (1 -
       recovery_fraction) * |ref|``, ``ref`` that algorithm's own team level before the
       malfunction.
    4. After it, ``method`` beats ``baseline`` with non-overlapping team 95% CIs.
    5. (with ``failed``, the labels of the agents malfunctioning at the end) After it, the
       failed agents fare better under ``method`` than under ``baseline``: each one's after
       score has non-overlapping 95% CIs, ``method``'s above (the rescue of Fig. 1c).

    Each verdict quotes the measured numbers and the paper's (``paper``, default
    :func:`~.tables.paper_table_one`).
    """
    check_table(table)
    if margin < 0 or not 0.0 < recovery_fraction <= 1.0:
        raise UserError(
            f"margin must be >= 0 and recovery_fraction in (0, 1], got {margin} and "
            f"{recovery_fraction}"
        )
    paper = paper_table_one() if paper is None else paper
    base, meth = algorithm_name(baseline), algorithm_name(method)
    present = set(table["algorithm"])
    missing = [a for a in (baseline, method) if a not in present]
    if missing:
        note = f"the table has no rows of {', '.join(missing)}"
        claims = [
            f"Before the malfunction, {base} and {meth} are both close to the optimum",
            f"Before the malfunction, {base} and {meth} perform comparably",
            f"After the malfunction, {meth} recovers and {base} does not",
            f"After the malfunction, {meth} beats {base} with non-overlapping 95% CIs",
        ]
        return [Verdict(claim, None, note) for claim in claims]
    labels = _labels(table[table["algorithm"].isin([baseline, method])])
    verdicts = [
        _claim_near_optimum(table, optimal, paper, labels, baseline, method, margin),
        _claim_comparable(table, paper, baseline, method),
        _claim_recovers(table, optimal, paper, baseline, method, recovery_fraction),
        _claim_beats(table, paper, labels, baseline, method),
    ]
    if failed:
        verdicts.append(_claim_rescues(table, failed, baseline, method))
    return verdicts


def _claim_rescues(
    table: pd.DataFrame, failed: Sequence[str], baseline: str, method: str
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    who = " and ".join(failed)
    claim = f"After the malfunction, {meth} rescues the failed {who} and {base} abandons it"
    numbers: dict[str, float] = {}
    parts = []
    holds: bool | None = True
    for label in failed:
        b_mean, b_low, b_high = _interval(_cell(table, baseline, label, "after"))
        m_mean, m_low, m_high = _interval(_cell(table, method, label, "after"))
        numbers[f"{baseline}.{label}"] = b_mean
        numbers[f"{method}.{label}"] = m_mean
        if not (math.isfinite(m_low) and math.isfinite(b_high)):
            holds = None
            parts.append(f"{label}: an interval is undefined (fewer than 2 runs)")
            continue
        separated = m_low > b_high
        holds = holds and separated if holds is not None else None
        parts.append(
            f"{label}: {meth} {_fmt(m_mean)} [{_fmt(m_low)}, {_fmt(m_high)}] "
            f"{'>' if separated else 'not above'} {base} {_fmt(b_mean)} [{_fmt(b_low)}, "
            f"{_fmt(b_high)}]"
        )
    return Verdict(claim, holds, "; ".join(parts), numbers)


def _paper_team(paper: pd.DataFrame, algorithm: str, phase: str) -> float:
    return _interval(_cell(paper, algorithm, TEAM, phase))[0]


def _claim_near_optimum(
    table: pd.DataFrame,
    optimal: Mapping[str, Mapping[str, float]] | None,
    paper: pd.DataFrame,
    labels: Sequence[str],
    baseline: str,
    method: str,
    margin: float,
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"Before the malfunction, {base} and {meth} are both close to the optimum"
    optimum = _optimum(table, optimal, "before")
    paper_means = {
        a: [_interval(_cell(paper, a, label, "before"))[0] for label in labels]
        for a in (baseline, method)
    }
    paper_text = "; paper: " + ", ".join(
        f"{algorithm_name(a)} {_fmt(min(v))}–{_fmt(max(v))} per agent"
        for a, v in paper_means.items()
        if v and all(math.isfinite(x) for x in v)
    )
    if not all(label in optimum for label in labels):
        means = ", ".join(
            f"{algorithm_name(a)} team {_fmt(_interval(_cell(table, a, TEAM, 'before'))[0])}"
            for a in (baseline, method)
        )
        return Verdict(claim, None, f"no before-malfunction optimum given ({means}){paper_text}")
    numbers: dict[str, float] = {}
    parts = []
    holds = True
    for algorithm in (baseline, method):
        deviations = []
        for label in labels:
            mean = _interval(_cell(table, algorithm, label, "before"))[0]
            numbers[f"{algorithm}.{label}"] = mean
            deviations.append(abs(mean - optimum[label]))
        worst = max(deviations) if deviations else math.nan
        numbers[f"{algorithm}.max_gap"] = worst
        holds = holds and math.isfinite(worst) and worst <= margin
        parts.append(f"{algorithm_name(algorithm)} at most {_fmt(worst)} from it")
    for label in labels:
        numbers[f"optimal.{label}"] = optimum[label]
    optimum_text = ", ".join(f"{label} {_fmt(optimum[label])}" for label in labels)
    evidence = (
        f"per-agent optimum {optimum_text}; {'; '.join(parts)} (margin {margin:g} per agent)"
        f"{paper_text}"
    )
    return Verdict(claim, holds, evidence, numbers)


def _claim_comparable(
    table: pd.DataFrame, paper: pd.DataFrame, baseline: str, method: str
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"Before the malfunction, {base} and {meth} perform comparably (team 95% CIs overlap)"
    b_mean, b_low, b_high = _interval(_cell(table, baseline, TEAM, "before"))
    m_mean, m_low, m_high = _interval(_cell(table, method, TEAM, "before"))
    numbers = {f"{baseline}.team": b_mean, f"{method}.team": m_mean}
    paper_text = (
        f"; paper: {base} {_fmt(_paper_team(paper, baseline, 'before'))}, "
        f"{meth} {_fmt(_paper_team(paper, method, 'before'))}"
    )
    if not all(math.isfinite(v) for v in (b_low, b_high, m_low, m_high)):
        return Verdict(
            claim, None, f"an interval is undefined (fewer than 2 runs){paper_text}", numbers
        )
    holds = b_low <= m_high and m_low <= b_high
    evidence = (
        f"team {base} {_fmt(b_mean)} [{_fmt(b_low)}, {_fmt(b_high)}], {meth} {_fmt(m_mean)} "
        f"[{_fmt(m_low)}, {_fmt(m_high)}]{paper_text}"
    )
    return Verdict(claim, holds, evidence, numbers)


def _claim_recovers(
    table: pd.DataFrame,
    optimal: Mapping[str, Mapping[str, float]] | None,
    paper: pd.DataFrame,
    baseline: str,
    method: str,
    fraction: float,
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"After the malfunction, {meth} recovers and {base} does not"
    after_optimum = _optimum(table, optimal, "after").get(TEAM)
    numbers: dict[str, float] = {}
    parts = []
    outcome = {}
    for algorithm in (baseline, method):
        after = _interval(_cell(table, algorithm, TEAM, "after"))[0]
        if after_optimum is not None and math.isfinite(after_optimum):
            reference = after_optimum
            threshold = after_optimum - AT_OPTIMUM
            what = f"the exact after-malfunction optimum {_fmt(reference)}, within {AT_OPTIMUM:g}"
        else:
            reference = _interval(_cell(table, algorithm, TEAM, "before"))[0]
            threshold = reference - (1.0 - fraction) * abs(reference)
            what = f"{fraction:.0%} of its own team level before the malfunction"
        numbers[f"{algorithm}.team_after"] = after
        numbers[f"{algorithm}.reference"] = reference
        if not (math.isfinite(after) and math.isfinite(reference)):
            return Verdict(claim, None, f"{algorithm_name(algorithm)} lacks team numbers", numbers)
        outcome[algorithm] = after >= threshold
        parts.append(
            f"{algorithm_name(algorithm)} team {_fmt(after)} vs {_fmt(threshold)} ({what}): "
            f"{'recovered' if outcome[algorithm] else 'not recovered'}"
        )
    holds = outcome[method] and not outcome[baseline]
    paper_text = (
        f"; paper: {base} {_fmt(_paper_team(paper, baseline, 'after'))}, "
        f"{meth} {_fmt(_paper_team(paper, method, 'after'))}"
    )
    return Verdict(claim, holds, "; ".join(parts) + paper_text, numbers, at_end=True)


def _claim_beats(
    table: pd.DataFrame, paper: pd.DataFrame, labels: Sequence[str], baseline: str, method: str
) -> Verdict:
    base, meth = algorithm_name(baseline), algorithm_name(method)
    claim = f"After the malfunction, {meth} beats {base} with non-overlapping 95% CIs"
    b_mean, _, b_high = _interval(_cell(table, baseline, TEAM, "after"))
    m_mean, m_low, _ = _interval(_cell(table, method, TEAM, "after"))
    numbers = {f"{baseline}.team": b_mean, f"{method}.team": m_mean}
    separated = 0
    for label in labels:
        _, _, high = _interval(_cell(table, baseline, label, "after"))
        _, low, _ = _interval(_cell(table, method, label, "after"))
        separated += int(math.isfinite(low) and math.isfinite(high) and low > high)
    numbers["agents_separated"] = float(separated)
    paper_agents = sum(
        int(
            _interval(_cell(paper, method, label, "after"))[1]
            > _interval(_cell(paper, baseline, label, "after"))[2]
        )
        for label in labels
    )
    paper_text = f"; paper: {paper_agents} of {len(labels)} agents separated"
    if not (math.isfinite(b_high) and math.isfinite(m_low)):
        return Verdict(
            claim,
            None,
            f"an interval is undefined (fewer than 2 runs){paper_text}",
            numbers,
            at_end=True,
        )
    holds = m_low > b_high
    evidence = (
        f"team: {meth} lower bound {_fmt(m_low)} {'>' if holds else '<='} {base} upper bound "
        f"{_fmt(b_high)} (means {_fmt(m_mean)} vs {_fmt(b_mean)}); {separated} of {len(labels)} "
        f"agents separated{paper_text}"
    )
    return Verdict(claim, holds, evidence, numbers, at_end=True)


def run_verdicts(
    table: pd.DataFrame,
    optimum: Mapping[str, Mapping[str, float]] | None,
    algorithms: Sequence[str],
    failed: Sequence[str] = (),
) -> list[Verdict]:
    """The verdicts of every (base, ``ca-`` variant) pair among ``algorithms``; ``failed``:
    the labels of the agents malfunctioning at the end of training."""
    verdicts: list[Verdict] = []
    for pair in algorithm_pairs(algorithms):
        if len(pair) == 2:
            verdicts += verdicts_vs_paper(
                table, optimum, baseline=pair[0], method=pair[1], failed=failed
            )
    return verdicts
