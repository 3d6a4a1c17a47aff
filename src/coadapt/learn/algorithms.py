"""The algorithm registry: six names, three mixers, CA on or off (paper, "Proposed Method").

IQL, VDN and QMIX differ only by mixer; each ``ca-`` variant shares its base's mixer and adds
collaborative adaptation (the relational network switches to support on a detection).
"""

from __future__ import annotations

from coadapt.errors import UserError

ALGORITHMS = ("iql", "vdn", "qmix", "ca-iql", "ca-vdn", "ca-qmix")
#: Mixer of each base algorithm; the CA- variants share their base's mixer (one trainer).
MIXERS = {"iql": "none", "vdn": "sum", "qmix": "qmix"}


def algorithm_parts(name: str) -> tuple[str, bool]:
    """``"ca-vdn"`` -> ``("sum", True)``: the mixer and whether collaborative adaptation is on."""
    key = name.lower()
    if key not in ALGORITHMS:
        raise UserError(f"unknown algorithm {name!r}; use one of {', '.join(ALGORITHMS)}")
    ca = key.startswith("ca-")
    return MIXERS[key.removeprefix("ca-")], ca
