"""The trainer's hyperparameters as the experiment config's sections: the agents' networks,
QMIX's mixer, learning, exploration, the relational network and the greedy test. Each is a
frozen, strict pydantic model (hashable, as the compiled chunk's cache needs); ``TrainerSpec``
holds them, so the trainer reads every value under its config key's name, checked once, here.

Every default is the paper's where the paper gives one (section "Models and Hyperparameters");
the choices the paper leaves open are marked "not in the paper" and documented in
docs/configuration.md.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, field_validator

from coadapt.sections import Section

#: The most episodes a run trains: every count stays a small int32 on the device.
MAX_EPISODES = 100_000_000
#: Episodes per compiled chunk: the config's ``run.chunk_episodes``, the trainer's
#: ``chunk_length``.
ChunkEpisodes = Annotated[int, Field(ge=1)]


class NetworkConfig(Section):
    hidden: tuple[int, ...] = (128, 128)
    share_parameters: bool = False  # not in the paper: it uses a separate MLP per agent

    @field_validator("hidden")
    @classmethod
    def _positive(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if any(h < 1 or h > 65_536 for h in value):
            raise ValueError("every hidden layer needs 1 to 65536 units")
        return value


class MixerConfig(Section):
    """QMIX's hypernetwork sizes (Rashid et al. 2018 defaults); unused by IQL and VDN."""

    embed_dim: int = Field(default=32, ge=1)
    hypernet_hidden: int = Field(default=64, ge=1)


class LearningConfig(Section):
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


class ExplorationConfig(Section):
    """Linear epsilon decay per episode; the paper gives only "linearly decreasing"."""

    eps_start: float = Field(default=1.0, ge=0.0, le=1.0)
    eps_end: float = Field(default=0.05, ge=0.0, le=1.0)
    decay_episodes: int = Field(default=1500, ge=1)
    # "episodes" (ours) or "steps": EPyMARL counts its schedule in environment steps.
    unit: Literal["episodes", "steps"] = "episodes"
    decay_steps: int = Field(default=50_000, ge=1)


class RelationsConfig(Section):
    """The relational network before any detection, and the support weight CA switches to."""

    before: str | list[Any] = "self"
    support_weight: float = Field(default=1.0, ge=0.0, le=1.0)
    # Rescale the network after a detection so its total weight stays the base network's
    # (not in the paper, whose Fig. 1c adds weight; docs/stability.md).
    keep_total_weight: bool = False


class EvaluationConfig(Section):
    test_every: int = Field(default=50, ge=1)
    # Claims about the strategy learned by the end of training are judged only when the
    # phase after the (first) malfunction is at least this long (0: always); a preset too
    # short to learn the rescue says so instead of printing a verdict (docs/results.md).
    min_after_episodes: int = Field(default=0, ge=0)
