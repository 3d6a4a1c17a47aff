"""What the paper states and what it leaves open: where a config departs from its text."""

from __future__ import annotations

from typing import Any

from coadapt.config.model import ExperimentConfig

#: The hyperparameters the paper states ("Models and Hyperparameters", "Experiments").
PAPER_STATED: dict[str, Any] = {
    "seeds": 10,
    "episodes": 25_000,
    "network.hidden": [128, 128],
    "network.share_parameters": False,
    "learning.lr": 1e-3,
    "learning.gamma": 0.99,
    "learning.batch_size": 32,
    "learning.updates_per_episode": 10,
    "learning.buffer_size": 50_000,
    "learning.target_update_every": 200,
    "evaluation.test_every": 50,
}

#: Choices the paper leaves open, with the customary value (Adam's, Algorithm 1's plain max,
#: "the squared TD-error") and why a run may differ from it.
PAPER_OPEN: dict[str, tuple[Any, str]] = {
    "learning.adam_eps": (
        1e-8,
        "the paper names Adam and its lr only; with Adam's customary 1e-8 every seed forgets "
        "the optimum before the malfunction, with 3.0 the steps shrink as the TD errors do "
        "(docs/stability.md)",
    ),
    "learning.double_q": (False, "Algorithm 1 takes the plain max of the target network"),
    "learning.loss": ("squared", "the paper: the squared TD-error"),
    "learning.grad_clip_norm": (None, "the paper clips nothing"),
    "learning.target_tau": (0.0, "the paper copies the target every k episodes"),
    "learning.truncation": ("bootstrap", "a timeout is not a terminal state of the world"),
    "learning.sample_unit": ("transition", "the paper samples b transitions"),
    "exploration.unit": ("episodes", "the paper: epsilon linearly decreasing"),
    "trigger.rearm": (
        "clock",
        "the paper switches Fig. 1(b) to 1(c) once and leaves re-arming open; v0.2 re-armed on "
        "a clock and acted on every later firing, healthy agents' re-learning dips included, "
        "which piled up support and collapsed 4 of 10 CA-VDN runs (docs/adaptation.md)",
    ),
    "relations.keep_total_weight": (
        False,
        "Fig. 1(c) adds support weight, which scales the team reward up after a detection; "
        "rescaling keeps every policy's ranking and the TD errors' scale (docs/stability.md)",
    ),
}


def _dotted(data: dict[str, Any], key: str) -> Any:
    value: Any = data
    for part in key.split("."):
        value = value[part]
    return value


def paper_departures(config: ExperimentConfig) -> list[tuple[str, str, str, str]]:
    """Where ``config`` departs from the paper's text: ``(key, value, the paper's, why)``."""
    data = config.model_dump(mode="json")
    rows = []
    for key, stated in PAPER_STATED.items():
        value = _dotted(data, key)
        if value != stated:
            rows.append((key, repr(value), repr(stated), "differs from a value the paper states"))
    for key, (usual, why) in PAPER_OPEN.items():
        value = _dotted(data, key)
        if value != usual:
            rows.append((key, repr(value), f"not stated (customary: {usual!r})", why))
    return rows
