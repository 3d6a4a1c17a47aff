"""Where a run came from: the package and git revision, and the ``config.toml`` it writes.

``config.toml`` is the fully resolved config under a comment header (provenance, the command
that wrote it and the config's fingerprint); :func:`read_run_config` reads a run folder's
back, :func:`read_provenance` its header.
"""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from coadapt.config.load import load_toml
from coadapt.config.model import ExperimentConfig, validate
from coadapt.errors import UserError
from coadapt.store.checkpoints import config_fingerprint


def package_version() -> str:
    try:
        return metadata.version("coadapt")
    except metadata.PackageNotFoundError:  # pragma: no cover - the package is installed
        return "unknown"


def git_revision() -> str | None:
    """``"<12 hex>"`` or ``"<12 hex> (with uncommitted changes)"`` from a checkout, else None."""
    root = Path(__file__).resolve().parents[3]
    if not (root / ".git").exists():
        return None
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{rev} (with uncommitted changes)" if status else rev


#: /proc/cpuinfo flags that change the code XLA:CPU emits or the kernels it runs: a run's bits
#: repeat on a CPU with the same ones (docs/reproduce.md, "What is reproducible").
ISA_FLAGS = ("sse4_2", "avx", "f16c", "fma", "avx2", "avx512f", "avx512bw", "avx512dq",
             "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16", "avx_vnni", "amx_tile",
             "amx_bf16", "amx_int8", "amx_fp16")  # fmt: skip


def _cpu_info() -> dict[str, str]:
    """The first processor's block of /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return {}
    info: dict[str, str] = {}
    for line in text.split("\n\n", 1)[0].splitlines():
        key, sep, value = line.partition(":")
        if sep:
            info.setdefault(key.strip(), value.strip())
    return info


def machine_provenance() -> dict[str, str]:
    """What decides a CPU run's bits besides the config: the CPU, the instruction-set
    extensions XLA can use, the JAX versions and ``XLA_FLAGS`` (the workers' own flags are a
    constant of the code, ``runtime.jobs.SINGLE_THREAD_XLA``)."""
    info = _cpu_info()
    flags = set(info.get("flags", "").split())
    versions = {}
    for dist in ("jax", "jaxlib"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = "absent"
    return {
        "cpu": f"{platform.machine()} {info.get('model name', platform.processor() or 'unknown')}",
        "cpu flags": " ".join(f for f in ISA_FLAGS if f in flags) or "unknown",
        "jax": versions["jax"],
        "jaxlib": versions["jaxlib"],
        "XLA_FLAGS": os.environ.get("XLA_FLAGS") or "(none)",
    }


def command_line(argv: list[str] | None = None) -> str:
    """This process's command (``sys.argv``) as one shell line: ``coadapt ...`` when it is the
    CLI (the ``coadapt`` script or ``python -m coadapt``), else as run (the Python API)."""
    args = list(sys.argv if argv is None else argv)
    program = Path(args[0]) if args else Path("python")
    cli = program.name == "coadapt" or program.parts[-2:] == ("coadapt", "__main__.py")
    line = shlex.join(["coadapt" if cli else str(program), *args[1:]])
    # One comment line in config.toml, whatever the arguments hold.
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in line)


def config_text(config: ExperimentConfig) -> str:
    """``config.toml``: a comment header (provenance, ignored by every TOML reader) + the config."""
    parts = [f"coadapt {package_version()}"]
    revision = git_revision()
    if revision:
        parts.append(f"git {revision}")
    parts.append(f"python {sys.version.split()[0]}")
    header = [
        "# coadapt experiment config, fully resolved (every key with a value, defaults included).",
        "# Run it again with `coadapt train --config <this file>`; # lines are comments.",
        f"# provenance: {'; '.join(parts)}",
        f"# command: {command_line()}",
        "# machine: " + "; ".join(f"{k}: {v}" for k, v in machine_provenance().items()),
        "# (the same config repeats bit for bit with the same machine line; docs/reproduce.md)",
        f"# fingerprint: {config_fingerprint(config)} (what --resume checks; name and [run] "
        "do not count)",
        "",
    ]
    return "\n".join(header) + config.to_toml()


def read_run_config(out_dir: str | os.PathLike[str]) -> ExperimentConfig:
    """The config of a run folder (its ``config.toml``)."""
    path = Path(out_dir) / "config.toml"
    if not path.is_file():
        raise UserError(
            f"{str(out_dir)!r} holds no coadapt run (no config.toml); pass the --out folder of "
            "`coadapt reproduce` or `coadapt train`"
        )
    data = load_toml(path)
    if not data:  # coadapt writes every key; read as defaults, it would be another config
        raise UserError(
            f"{str(path)!r} is empty; restore the run's config (every run writes it whole), or "
            "rerun it with --force"
        )
    return validate(data)


#: The header lines of ``config.toml`` that :func:`read_provenance` reads.
_HEADER_KEYS = ("provenance", "command", "machine")


def read_provenance(out_dir: str | os.PathLike[str]) -> dict[str, str]:
    """The provenance, command and machine lines of a run folder's ``config.toml`` header
    (those it has: a run written before coadapt recorded its command has none)."""
    found: dict[str, str] = {}
    for line in (Path(out_dir) / "config.toml").read_text(errors="replace").splitlines():
        if not line.startswith("#"):
            break
        key, sep, value = line[1:].strip().partition(": ")
        if sep and key in _HEADER_KEYS:
            found.setdefault(key, value)
    return found


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: data}


def config_differences(old: ExperimentConfig, new: ExperimentConfig) -> list[str]:
    """``["seeds: 10 -> 4", ...]`` over the keys that change a result (not name, not [run])."""
    a = _flat({k: v for k, v in old.model_dump(mode="json").items() if k not in ("name", "run")})
    b = _flat({k: v for k, v in new.model_dump(mode="json").items() if k not in ("name", "run")})
    return [
        f"{k}: {a.get(k)!r} -> {b.get(k)!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k)
    ]
