"""Typed, validated experiment configs (TOML on disk, pydantic in memory): the model, its
checks across sections, and :func:`validate`, the one validation.

Each section is defined in the lowest layer that reads it (the trigger's in
:mod:`coadapt.adapt.trigger`, the trainer's in :mod:`coadapt.learn.sections`), with its bounds:
the one check of each value, which the library's own API calls too. This model composes them.

Every default is the paper's where the paper gives one (section "Models and Hyperparameters");
the choices the paper leaves open are marked "not in the paper" and documented in
docs/configuration.md.
"""

from __future__ import annotations

import json
from typing import Any, Literal

import tomli_w
from pydantic import Field, ValidationError, field_validator, model_validator

from coadapt import relations
from coadapt.adapt.trigger import TriggerConfig
from coadapt.env.core import agent_index, parse_malfunction
from coadapt.env.layouts import default_max_steps, get_layout
from coadapt.errors import CoadaptError, ConfigError
from coadapt.learn.algorithms import ALGORITHMS
from coadapt.learn.sections import (
    MAX_EPISODES,
    ChunkEpisodes,
    EvaluationConfig,
    ExplorationConfig,
    LearningConfig,
    MixerConfig,
    NetworkConfig,
    RelationsConfig,
)
from coadapt.sections import Section, format_error

#: Bounds that keep every count a small int32 on the device (and a run's arrays in memory);
#: ``MAX_EPISODES`` is the learning section's.
MAX_SEEDS = 10_000
MAX_SEED = 2**31 - 1 - MAX_SEEDS


class EnvConfig(Section):
    layout: str = "paper"
    max_steps: int | None = Field(default=None, ge=1, le=10_000)
    resource_reward: float = 10.0
    step_penalty: float = Field(default=1.0, ge=0.0)


class MalfunctionSpec(Section):
    agent: str = "agent_3"
    type: str = "immobile"
    episode: int = Field(default=5000, ge=0)

    @field_validator("type")
    @classmethod
    def _known_type(cls, value: str) -> str:
        parse_malfunction(value)
        return value


class RunConfig(Section):
    chunk_episodes: ChunkEpisodes = 500
    workers: int = Field(default=0, ge=0)  # 0: one process per core (CPU), one process on a GPU
    # Live tracking backends (runtime/tracking.py); they never change a result.
    loggers: tuple[Literal["csv", "tensorboard", "wandb", "mlflow"], ...] = ()


class ExperimentConfig(Section):
    name: str = "experiment"
    algorithms: tuple[str, ...] = ("vdn", "ca-vdn")
    seeds: int = Field(default=10, ge=1, le=MAX_SEEDS)
    seed_offset: int = Field(default=0, ge=0, le=MAX_SEED)
    episodes: int = Field(default=25_000, ge=1, le=MAX_EPISODES)
    env: EnvConfig = EnvConfig()
    malfunctions: tuple[MalfunctionSpec, ...] = (MalfunctionSpec(),)
    network: NetworkConfig = NetworkConfig()
    mixer: MixerConfig = MixerConfig()
    learning: LearningConfig = LearningConfig()
    exploration: ExplorationConfig = ExplorationConfig()
    trigger: TriggerConfig = TriggerConfig()
    relations: RelationsConfig = RelationsConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    run: RunConfig = RunConfig()

    @field_validator("algorithms")
    @classmethod
    def _known_algorithms(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if not value:
            raise ValueError("give at least one algorithm")
        for name in value:
            if name.lower() not in ALGORITHMS:
                raise ValueError(f"unknown algorithm {name!r}; use one of {', '.join(ALGORITHMS)}")
        lowered = tuple(v.lower() for v in value)
        twice = next((a for i, a in enumerate(lowered) if a in lowered[:i]), None)
        if twice is not None:
            raise ValueError(f"algorithm {twice!r} is listed twice; list each algorithm once")
        return lowered

    @field_validator("name")
    @classmethod
    def _safe_name(cls, value: str) -> str:
        check_run_name(value)
        return value

    @model_validator(mode="after")
    def _consistent(self) -> ExperimentConfig:
        check_consistent(self)
        return self

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seed_offset, self.seed_offset + self.seeds))

    def to_toml(self) -> str:
        return tomli_w.dumps(_drop_none(self.model_dump(mode="json")))


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_drop_none(v) for v in value]
    return value


def validate(data: dict[str, Any]) -> ExperimentConfig:
    """A dict to a config; an unknown key, a wrong type or a bad value names the key.

    The one validation of a config: ``config validate``, ``train``, ``reproduce``, sweeps and
    the Python API all come through here (strict types, finite numbers, and the checks across
    sections of :func:`check_consistent`).
    """
    if not isinstance(data, dict):
        raise ConfigError(
            f"a config is a table of keys (a dict, a TOML file or a preset), not "
            f"{type(data).__name__}; e.g. coadapt.load_config(preset='tiny')"
        )
    try:
        # JSON mode: TOML's arrays validate as tuples while strict mode still refuses
        # bool-as-int and numeric strings. (TOML dates become strings and are refused.)
        text = json.dumps(data, default=str, allow_nan=True)
        return ExperimentConfig.model_validate_json(text)
    except ValidationError as exc:
        if "recursion limit" in str(exc):  # pydantic's JSON parser, a few hundred levels deep
            raise ConfigError("config: values nested too deeply; flatten them") from None
        raise ConfigError(format_error(exc, model=ExperimentConfig)) from None
    except RecursionError:  # json.dumps of a value (or a --set key) thousands of levels deep
        raise ConfigError("config: values nested too deeply; flatten them") from None
    except (TypeError, ValueError) as exc:
        if isinstance(exc, CoadaptError):
            raise
        raise ConfigError(f"config: not a table of TOML values ({exc})") from None


#: A run's name is a folder under the output root (``runs/<name>``): at most this long.
MAX_NAME = 200


def check_run_name(name: str) -> None:
    """A run's name is its folder under the output root (``runs/<name>``; a sweep's cells are
    ``<sweep>/<cell>``): relative, no ``.``/``..`` part, no control characters, not too long."""
    usage = "use letters, digits, '-', '_' and '.', e.g. name = \"my-run\""
    if not name.strip():
        raise ValueError(f"a name is needed; {usage}")
    if len(name) > MAX_NAME:
        raise ValueError(
            f"{len(name)} characters is too long for a folder name (at most {MAX_NAME})"
        )
    if any(ord(ch) < 32 or ch in "\\:" for ch in name):
        raise ValueError(f"{name!r} holds a control character, a backslash or a colon; {usage}")
    parts = name.split("/")
    if name.startswith(("/", "~")) or any(part in ("", ".", "..") for part in parts):
        raise ValueError(f"{name!r} would leave the output folder (runs/<name>); {usage}")
    if any(len(part.encode()) > 100 for part in parts):
        raise ValueError(f"a part of {name!r} is too long for a folder name (100 bytes at most)")


def check_consistent(config: ExperimentConfig) -> None:
    """What no single key can check: the agents, relations and malfunction schedule against the
    layout and the run's length, the replay buffer against an episode, and epsilon's decay.
    Each message starts with the key it names."""
    try:
        layout = get_layout(config.env.layout)
    except CoadaptError as exc:
        raise ValueError(f"env.layout: {exc}") from None
    n = layout.n_agents
    last: dict[int, tuple[int, str, int]] = {}  # agent -> (entry, type, episode)
    for i, spec in enumerate(config.malfunctions):
        where = f"malfunctions.{i}"
        try:
            k = agent_index(spec.agent, n)
        except CoadaptError as exc:
            raise ValueError(f"{where}.agent: {exc}") from None
        if spec.episode >= config.episodes:
            raise ValueError(
                f"{where}.episode: the malfunction at episode {spec.episode} is not before the "
                f"end of training ({config.episodes} episodes); schedule it earlier or train "
                "more episodes"
            )
        kind = spec.type.strip().lower()
        if k in last:
            j, earlier, at = last[k]
            if spec.episode == at:
                raise ValueError(
                    f"{where}: agent_{k} has two malfunctions at episode {at} (entries {j} and "
                    f"{i}); give one per agent and episode"
                )
            if spec.episode < at:
                raise ValueError(
                    f"{where}: agent_{k}'s malfunctions must be listed in episode order (episode "
                    f"{spec.episode} after {at})"
                )
            if kind == earlier:
                raise ValueError(
                    f"{where}: agent_{k} is already {kind} from episode {at} (entry {j}); drop "
                    "the duplicate"
                )
        last[k] = (i, kind, spec.episode)
    network = config.relations.before
    try:
        if isinstance(network, str):
            relations.parse_relations(network, n)
        else:
            relations.RelationalNetwork.from_edges(n, network)
    except CoadaptError as exc:
        raise ValueError(f"relations.before: {exc}") from None
    steps = config.env.max_steps or default_max_steps(layout)
    if config.learning.buffer_size < steps:
        raise ValueError(
            f"learning.buffer_size: {config.learning.buffer_size} transitions hold less than one "
            f"episode ({steps} steps); give at least {steps}"
        )
    exploration = config.exploration
    if exploration.eps_end > exploration.eps_start:
        raise ValueError(
            f"exploration.eps_end: {exploration.eps_end} is above eps_start "
            f"({exploration.eps_start}); epsilon decays, so give eps_end <= eps_start"
        )
