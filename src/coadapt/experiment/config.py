"""Typed, validated experiment configs (TOML on disk, pydantic in memory).

Every default is the paper's where the paper gives one (section "Models and Hyperparameters");
the choices the paper leaves open are marked "not in the paper" and documented in
docs/configuration.md.
"""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from coadapt.errors import CoadaptError, ConfigError, os_error_message
from coadapt.experiment.config_checks import check_consistent, check_run_name, format_error

# The registry lives in learn/; re-exported for the config's validators and older imports.
from coadapt.learn.algorithms import ALGORITHMS as ALGORITHMS
from coadapt.learn.algorithms import MIXERS as MIXERS
from coadapt.learn.algorithms import algorithm_parts as algorithm_parts

#: Bounds that keep every count a small int32 on the device (and a run's arrays in memory).
MAX_SEEDS = 10_000
MAX_SEED = 2**31 - 1 - MAX_SEEDS
MAX_EPISODES = 100_000_000


class _Section(BaseModel):
    # Strict: no bool-as-int (``seeds=true``), no float-as-int (``seeds=1e20``), no strings as
    # numbers; and every float finite (``learning.lr=inf`` would train on NaN losses).
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class EnvConfig(_Section):
    layout: str = "paper"
    max_steps: int | None = Field(default=None, ge=1, le=10_000)
    resource_reward: float = 10.0
    step_penalty: float = Field(default=1.0, ge=0.0)


class MalfunctionSpec(_Section):
    agent: str = "agent_3"
    type: str = "immobile"
    episode: int = Field(default=5000, ge=0)

    @field_validator("type")
    @classmethod
    def _known_type(cls, value: str) -> str:
        from coadapt.env.core import parse_malfunction

        parse_malfunction(value)
        return value


class NetworkConfig(_Section):
    hidden: tuple[int, ...] = (128, 128)
    share_parameters: bool = False  # not in the paper: it uses a separate MLP per agent

    @field_validator("hidden")
    @classmethod
    def _positive(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if any(h < 1 or h > 65_536 for h in value):
            raise ValueError("every hidden layer needs 1 to 65536 units")
        return value


class MixerConfig(_Section):
    """QMIX's hypernetwork sizes (Rashid et al. 2018 defaults); unused by IQL and VDN."""

    embed_dim: int = Field(default=32, ge=1)
    hypernet_hidden: int = Field(default=64, ge=1)


class LearningConfig(_Section):
    lr: float = Field(default=1e-3, gt=0.0)
    # Not in the paper, which names Adam and its lr only. 3.0, not Adam's customary 1e-8, keeps
    # the learners from forgetting the optimum (docs/stability.md); `paper-literal` uses 1e-8.
    adam_eps: float = Field(default=3.0, gt=0.0)
    gamma: float = Field(default=0.99, ge=0.0, le=1.0)
    batch_size: int = Field(default=32, ge=1, le=1_000_000)
    updates_per_episode: int = Field(default=10, ge=0, le=100_000)
    buffer_size: int = Field(default=50_000, ge=1, le=100_000_000)
    target_update_every: int = Field(default=200, ge=1, le=MAX_EPISODES)  # episodes (paper's k)
    double_q: bool = False
    # Not in the paper (it says "the squared TD-error"); see docs/stability.md.
    loss: Literal["squared", "huber"] = "squared"
    huber_delta: float = Field(default=1.0, gt=0.0)
    grad_clip_norm: float | None = Field(default=None, gt=0.0)  # None: no clipping
    # 0: the paper's hard copy every k episodes; > 0: a Polyak update after every episode.
    target_tau: float = Field(default=0.0, ge=0.0, le=1.0)
    truncation: Literal["bootstrap", "terminal"] = "bootstrap"
    # "transition": b transitions per update (the paper); "episode": b whole episodes, the
    # loss averaged over their valid steps (EPyMARL).
    sample_unit: Literal["transition", "episode"] = "transition"


class ExplorationConfig(_Section):
    """Linear epsilon decay per episode; the paper gives only "linearly decreasing"."""

    eps_start: float = Field(default=1.0, ge=0.0, le=1.0)
    eps_end: float = Field(default=0.05, ge=0.0, le=1.0)
    decay_episodes: int = Field(default=1500, ge=1)
    # "episodes" (ours) or "steps": EPyMARL counts its schedule in environment steps.
    unit: Literal["episodes", "steps"] = "episodes"
    decay_steps: int = Field(default=50_000, ge=1)


class TriggerConfig(_Section):
    """The malfunction trigger (``coadapt.adapt.MalfunctionTrigger``); the one home of its
    defaults. Wider than a 50/200 detector, which raised a false alarm on
    learning noise in a pilot (2 seeds, VDN, malfunction at 2,000; docs/adaptation.md)."""

    mode: Literal["detect", "oracle", "off"] = "detect"
    window: int = Field(default=100, ge=1)
    reference_window: int = Field(default=300, ge=2)
    threshold: float = Field(default=12.0, ge=0.0)
    z: float = Field(default=4.0, ge=0.0)
    name_fraction: float = Field(default=0.5, gt=0.0, le=1.0)
    # Episodes after epsilon reaches its floor before the trigger arms ("after converging").
    settle_episodes: int = Field(default=500, ge=0)
    # Not in the paper, which switches the network once: how a firing acts and when the
    # trigger re-arms (clock: v0.2; docs/adaptation.md measures the three).
    rearm: Literal["clock", "per-agent", "converged"] = "converged"
    # The two-sided Page-Hinkley test of ``converged``: a drift allowance per episode and the
    # alarm threshold, in reward units (docs/adaptation.md).
    converge_delta: float = Field(default=1.0, ge=0.0)
    converge_lambda: float = Field(default=100.0, ge=0.0)
    # ``converged``: how long a later drop must persist before the trigger acts on it.
    confirm_episodes: int = Field(default=2000, ge=0)


class RelationsConfig(_Section):
    """The relational network before any detection, and the support weight CA switches to."""

    before: str | list[Any] = "self"
    support_weight: float = Field(default=1.0, ge=0.0, le=1.0)
    # Rescale the network after a detection so its total weight stays the base network's
    # (not in the paper, whose Fig. 1c adds weight; docs/stability.md).
    keep_total_weight: bool = False


class EvaluationConfig(_Section):
    test_every: int = Field(default=50, ge=1)
    # Claims about the strategy learned by the end of training are judged only when the
    # phase after the (first) malfunction is at least this long (0: always); a preset too
    # short to learn the rescue says so instead of printing a verdict (docs/results.md).
    min_after_episodes: int = Field(default=0, ge=0)


class RunConfig(_Section):
    chunk_episodes: int = Field(default=500, ge=1)
    workers: int = Field(default=0, ge=0)  # 0: one process per core (CPU), one process on a GPU
    # Live tracking backends (experiment/tracking.py); they never change a result.
    loggers: tuple[Literal["csv", "tensorboard", "wandb", "mlflow"], ...] = ()


class ExperimentConfig(_Section):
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
            f"{type(data).__name__}; e.g. coadapt.experiment.config.load_config(preset='tiny')"
        )
    try:
        # JSON mode: TOML's arrays validate as tuples while strict mode still refuses
        # bool-as-int and numeric strings. (TOML dates become strings and are refused.)
        text = json.dumps(data, default=str, allow_nan=True)
        return ExperimentConfig.model_validate_json(text)
    except ValidationError as exc:
        if "recursion limit" in str(exc):  # pydantic's JSON parser, a few hundred levels deep
            raise ConfigError("config: values nested too deeply; flatten them") from None
        raise ConfigError(format_error(exc)) from None
    except RecursionError:  # json.dumps of a value (or a --set key) thousands of levels deep
        raise ConfigError("config: values nested too deeply; flatten them") from None
    except (TypeError, ValueError) as exc:
        if isinstance(exc, CoadaptError):
            raise
        raise ConfigError(f"config: not a table of TOML values ({exc})") from None


def _parse_value(raw: str) -> Any:
    if "\n" in raw or "\r" in raw:  # TOML would read the rest as more keys, silently dropped
        raise ConfigError(f"--set value {raw!r} holds a line break; give one key=value per --set")
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw
    except RecursionError:  # Python's TOML parser recurses once per nesting level
        raise ConfigError(f"--set value {raw[:40]!r}... is nested too deeply; flatten it") from None


def apply_overrides(data: dict[str, Any], overrides: list[str] | None) -> dict[str, Any]:
    """``["learning.lr=3e-4", "seeds=2"]``: dotted keys, TOML values (bare words are strings)."""
    out = _deep_copy(data)
    for item in overrides or []:
        if "=" not in item:
            raise CoadaptError(f"--set {item!r}: expected key=value, e.g. --set learning.lr=3e-4")
        key, raw = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise CoadaptError(f"--set {item!r}: empty key")
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise CoadaptError(f"--set {item!r}: {part} is not a section")
            node = child
        node[parts[-1]] = _parse_value(raw.strip())
    return out


def _deep_copy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deep_copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deep_copy(v) for v in value]
    return value


def preset_names() -> list[str]:
    folder = resources.files("coadapt") / "configs"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def preset_text(name: str) -> str:
    path = resources.files("coadapt") / "configs" / f"{name}.toml"
    if not path.is_file():
        raise CoadaptError(f"unknown preset {name!r}; use one of {', '.join(preset_names())}")
    return path.read_text()


def load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {str(p)!r} is a folder; give a TOML file")
    if not p.exists():
        raise ConfigError(f"config file {str(p)!r} does not exist; check the path")
    if not p.is_file():  # /dev/null, a FIFO, a socket
        raise ConfigError(f"config file {str(p)!r} is not a regular file; give a TOML file")
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"config file {str(p)!r} is not UTF-8 text; give a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {exc}") from None
    except RecursionError:  # Python's TOML parser recurses once per nesting level
        raise ConfigError(
            f"config file {str(p)!r} nests its values too deeply; flatten it"
        ) from None
    except OSError as exc:
        raise ConfigError(f"config file: {os_error_message(exc, str(p))}") from None


def load_config(
    source: str | Path | None = None,
    overrides: list[str] | None = None,
    preset: str | None = None,
) -> ExperimentConfig:
    """A config from a file or a shipped preset, with ``--set`` overrides applied."""
    if preset is not None:
        data = tomllib.loads(preset_text(preset))
    elif source is not None:
        data = load_toml(source)
    else:
        data = {}
    return validate(apply_overrides(data, overrides))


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


def state_template(config: ExperimentConfig, algorithm: str, seeds: list[int]) -> tuple:
    """``(trainer, jax.eval_shape of its state for seeds)``: what a checkpoint must match."""
    import jax

    trainer = make_trainer(config, algorithm)
    return trainer, jax.eval_shape(lambda: trainer.init_batch(seeds))


def make_trainer(config: ExperimentConfig, algorithm: str) -> Any:
    """The one bridge from a config to the config-free ``coadapt.learn.trainer.Trainer``."""
    import jax.numpy as jnp

    from coadapt import relations
    from coadapt.adapt.trigger import MalfunctionTrigger
    from coadapt.env import core
    from coadapt.env.malfunctions import schedule_from
    from coadapt.learn.trainer import Trainer, TrainerSpec

    mixer, ca = algorithm_parts(algorithm)
    env = config.env
    params = core.make_params(
        env.layout, env.max_steps, None, env.resource_reward, env.step_penalty
    )
    learning, exploration, t = config.learning, config.exploration, config.trigger
    spec = TrainerSpec(
        algorithm=algorithm,
        mixer=mixer,
        ca=ca,
        n_agents=params.n_agents,
        obs_dim=params.obs_dim,
        max_steps=params.max_steps,
        hidden=tuple(config.network.hidden),
        share_parameters=config.network.share_parameters,
        embed_dim=config.mixer.embed_dim,
        hypernet_hidden=config.mixer.hypernet_hidden,
        lr=learning.lr,
        adam_eps=learning.adam_eps,
        gamma=learning.gamma,
        batch_size=learning.batch_size,
        updates=learning.updates_per_episode,
        buffer_size=learning.buffer_size,
        target_every=learning.target_update_every,
        double_q=learning.double_q,
        loss=learning.loss,
        huber_delta=learning.huber_delta,
        grad_clip_norm=learning.grad_clip_norm,
        target_tau=learning.target_tau,
        truncation=learning.truncation,
        sample_unit=learning.sample_unit,
        eps_start=exploration.eps_start,
        eps_end=exploration.eps_end,
        eps_decay=exploration.decay_episodes,
        eps_unit=exploration.unit,
        eps_decay_steps=exploration.decay_steps,
        test_every=config.evaluation.test_every,
        support_weight=config.relations.support_weight,
        keep_total_weight=config.relations.keep_total_weight,
        settle_episodes=t.settle_episodes,
        trigger=MalfunctionTrigger(
            mode=t.mode,
            window=t.window,
            reference_window=t.reference_window,
            threshold=t.threshold,
            z=t.z,
            name_fraction=t.name_fraction,
            rearm=t.rearm,
            converge_delta=t.converge_delta,
            converge_lambda=t.converge_lambda,
            confirm_episodes=t.confirm_episodes,
        ),
    )
    before = config.relations.before
    if isinstance(before, str):
        network = relations.parse_relations(before, params.n_agents)
    else:
        network = relations.RelationalNetwork.from_edges(params.n_agents, before)
    schedule = schedule_from(
        [(m.agent, m.type, m.episode) for m in config.malfunctions], params.n_agents
    )
    return Trainer(spec, params, jnp.asarray(network.weights), schedule, config.run.chunk_episodes)
