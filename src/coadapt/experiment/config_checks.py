"""The experiment config's checks that no single key can make (called by its validators in
``experiment.config``, the one validation), and its one-line error messages."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from coadapt.errors import CoadaptError

if TYPE_CHECKING:
    from coadapt.experiment.config import ExperimentConfig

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
    from coadapt import relations
    from coadapt.env.core import agent_index
    from coadapt.env.layouts import default_max_steps, get_layout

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


def format_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    key = ".".join(str(p) for p in err["loc"])
    msg = str(err["msg"]).removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = "unknown key; check the spelling against `coadapt config show paper`"
    elif err["type"] in ("int_type", "int_from_float", "int_parsing"):
        msg = f"expected a whole number, got {_shown(err.get('input'))}"
    elif err["type"] in ("float_type", "float_parsing"):
        msg = f"expected a number, got {_shown(err.get('input'))}"
    elif err["type"] in ("bool_type", "bool_parsing"):
        msg = f"expected true or false, got {_shown(err.get('input'))}"
    elif err["type"] == "finite_number":
        msg = f"expected a finite number, got {_shown(err.get('input'))}"
    elif err["type"] == "string_type":
        msg = f"expected a string, got {_shown(err.get('input'))}"
    elif err["type"] in ("model_type", "model_attributes_type", "dict_type"):
        got = _shown(err.get("input"))
        if len(err["loc"]) == 1:  # a section: [learning], or --set learning.lr=...
            msg = f"expected a table of keys ([{key}] in TOML, or --set {key}.KEY=VALUE), got {got}"
        else:  # an entry of a list of tables, e.g. one malfunction
            msg = f"expected a table of keys, e.g. {{agent='agent_3', ...}}, got {got}"
    # A check across sections names its own key (e.g. "malfunctions.0.episode: ...").
    return f"config: {key}: {msg}" if key else f"config: {msg}"


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
