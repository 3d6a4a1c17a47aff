"""The package's shape: the layers' import rule, the report layer never imports JAX, no
source file is too long, the README's map of the code."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "coadapt"
#: The longest a source file may be.
MAX_LINES = 500
#: Over the limit today, to be split by their owner (issue 10, part 1); this list only shrinks.
KNOWN_LONG: set[str] = set()


def test_the_report_layer_imports_neither_jax_nor_the_experiment() -> None:
    modules = sorted(p.stem for p in (SRC / "report").glob("*.py") if p.stem != "__init__")
    code = (
        "import sys\n"
        + "".join(f"import coadapt.report.{m}\n" for m in modules)
        + "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax')"
        " or m.startswith(('coadapt.experiment', 'coadapt.env', 'coadapt.learn')))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "", result.stdout


def test_no_source_file_is_over_500_lines() -> None:
    long = {
        str(p.relative_to(SRC)): n
        for p in SRC.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_LINES
        and str(p.relative_to(SRC)) not in KNOWN_LONG
    }
    assert not long, f"split these by concept: {long}"


#: The dependency rule of docs/architecture.md: what each top-level part of the package may
#: import (besides itself). ``__init__`` and ``__main__`` are the entry points, above all.
_BASE = {"errors", "io", "agents"}
_NUMERICS = _BASE | {"numerics"}
ALLOWED_IMPORTS = {
    "errors": set(),
    "numerics": set(),
    "io": _BASE,
    "agents": _BASE,
    "env": _NUMERICS,
    "relations": _NUMERICS | {"env"},
    "adapt": _NUMERICS | {"env", "relations"},
    "learn": _NUMERICS | {"env", "relations", "adapt"},
    "report": _BASE,
    "experiment": _NUMERICS | {"env", "relations", "adapt", "learn", "report"},
    "cli": _NUMERICS | {"env", "relations", "adapt", "learn", "report", "experiment"},
}


def _coadapt_imports(path: Path, source: str | None = None) -> set[str]:
    """The top-level parts of coadapt that the module at ``path`` (its text: ``source``, or
    the file's) imports, however spelled: absolute, ``from coadapt import x``, relative, or
    inside a function."""
    import ast

    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    package = parts[:-1]  # a module's package; an __init__'s own package
    found = set()
    text = path.read_text() if source is None else source
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            names = [alias.name.split(".") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            start = package[: len(package) - node.level + 1] if node.level else []
            base = start + (node.module.split(".") if node.module else [])
            names = [base + [alias.name] for alias in node.names]
        else:
            continue
        found |= {name[1] for name in names if name[0] == "coadapt" and len(name) > 1}
    return found


def test_each_layer_imports_only_the_layers_below_it() -> None:
    offenders = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC)
        part = rel.parts[0].removesuffix(".py")
        if part in ("__init__", "__main__"):
            continue
        bad = _coadapt_imports(path) - ALLOWED_IMPORTS[part] - {part}
        if bad:
            offenders.append(f"{rel} imports coadapt.{', coadapt.'.join(sorted(bad))}")
    assert not offenders, offenders


def test_the_import_rule_sees_every_spelling() -> None:
    module = SRC / "learn" / "replay.py"
    spellings = {
        "from coadapt import report": {"report"},
        "def f():\n    from ..experiment import config": {"experiment"},
        "from . import networks": {"learn"},
        "import coadapt.cli.train_cmd as t": {"cli"},
        "from .. import errors": {"errors"},
        "import numpy": set(),
    }
    for code, expected in spellings.items():
        assert _coadapt_imports(module, code) == expected, code


def _readme_map() -> dict[str, str]:
    """The README's "Layout of the code" block under ``src/coadapt/``: text per top entry."""
    import re

    readme = (SRC.parents[1] / "README.md").read_text()
    block = readme.split("## Layout of the code", 1)[1].split("```", 2)[1]
    sections: dict[str, str] = {}
    current = None
    for line in block.splitlines():
        top = re.match(r"^  (\S+)", line)
        if top:
            current = top.group(1)
            sections[current] = ""
        elif not line.startswith("   "):
            current = None  # tests/, benchmarks/, ...: outside src/coadapt
        if current is not None:
            sections[current] += " " + line
    return sections


def test_the_readme_map_of_the_code_matches_the_tree() -> None:
    import re

    sections = _readme_map()
    missing, stale = [], []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC)
        if rel.name in ("__init__.py", "__main__.py") and len(rel.parts) == 1:
            continue
        top = rel.parts[0] + ("/" if len(rel.parts) > 1 else "")
        text = sections.get(top, "")
        if rel.name not in text and not (rel.name == "__init__.py" and top != "cli/"):
            missing.append(str(rel))
    for top, text in sections.items():
        if not top.endswith("/") or top == "configs/":
            continue
        for name in re.findall(r"[\w]+\.py", text):
            if not any((SRC / top).rglob(name)):
                stale.append(f"{top}{name}")
    assert not missing, f"the README's map of the code does not name: {missing}"
    assert not stale, f"the README's map of the code names files that do not exist: {stale}"
