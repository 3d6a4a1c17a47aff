"""Names and display order of algorithms, agents and phases: plain strings, no numerics.

``"ca-vdn"`` is ``"CA-VDN"`` in every table and figure; ``algorithm_pairs`` groups each base
algorithm with its ``ca-`` variant, as the figures and the verdicts compare them.
"""

from __future__ import annotations

from collections.abc import Sequence

PHASES = ("before", "after")
TEAM = "team"
OPTIMAL = "optimal"
#: Display order of the algorithms this project trains.
ALGORITHM_ORDER = ("vdn", "ca-vdn", "qmix", "ca-qmix", "iql", "ca-iql")
_ALGORITHM_NAMES = {
    "vdn": "VDN",
    "ca-vdn": "CA-VDN",
    "qmix": "QMIX",
    "ca-qmix": "CA-QMIX",
    "iql": "IQL",
    "ca-iql": "CA-IQL",
    OPTIMAL: "Optimal",
}
PHASE_NAMES = {"before": "Before Malfunction", "after": "After Malfunction"}


def algorithm_name(algorithm: str) -> str:
    """``"ca-vdn"`` -> ``"CA-VDN"`` (the paper's spelling); unknown names are upper-cased."""
    return _ALGORITHM_NAMES.get(algorithm, algorithm.upper())


def agent_name(label: str) -> str:
    """``"blue"`` -> ``"Blue Agent"`` (Table I's row names); ``"team"`` -> ``"Team (sum)"``."""
    if label == TEAM:
        return "Team (sum)"
    return f"{label.capitalize()} Agent"


def algorithm_sort_key(algorithm: str) -> tuple[int, str]:
    """Known algorithms in :data:`ALGORITHM_ORDER`, then others by name, ``optimal`` last."""
    if algorithm == OPTIMAL:
        return (len(ALGORITHM_ORDER) + 1, "")
    if algorithm in ALGORITHM_ORDER:
        return (ALGORITHM_ORDER.index(algorithm), "")
    return (len(ALGORITHM_ORDER), algorithm)


def algorithm_pairs(algorithms: Sequence[str]) -> list[tuple[str, ...]]:
    """Each base algorithm with its ``ca-`` variant where both are present, else alone."""
    present = list(algorithms)
    groups: list[tuple[str, ...]] = []
    used: set[str] = set()
    for name in present:
        if name in used:
            continue
        base = name.removeprefix("ca-")
        group = (base, f"ca-{base}")
        chosen = group if all(a in present for a in group) else (name,)
        groups.append(chosen)
        used.update(chosen)
    return groups
