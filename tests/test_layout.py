"""The package's shape: the layers' import rule, no import cycle between modules, the report
layers never import JAX, no package or source file is too large, imports inside functions
only where they buy start-up time, and docs/architecture.md's map of the code."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "coadapt"
#: The longest a source file may be.
MAX_LINES = 500
#: The most modules (``__init__.py`` included) and lines a package folder may hold of its own
#: (its subpackages not counted).
MAX_PACKAGE_MODULES = 12
MAX_PACKAGE_LINES = 2_700

#: The dependency rule of docs/architecture.md: what each top-level part of the package may
#: import (besides itself). ``__init__`` and ``__main__`` are the entry points, above all.
_BASE = {"errors", "io", "agents", "defaults", "sections"}
_NUMERICS = _BASE | {"numerics"}
_LEARN = _NUMERICS | {"env", "relations", "adapt", "learn"}
ALLOWED_IMPORTS: dict[str, set[str]] = {
    "errors": set(),
    "defaults": set(),
    "numerics": set(),
    "sections": {"errors"},
    "io": {"errors"},
    "agents": {"errors"},
    "env": _NUMERICS,
    "solver": _NUMERICS | {"env"},
    "relations": _NUMERICS | {"env"},
    "adapt": _NUMERICS | {"env", "relations"},
    "learn": _NUMERICS | {"env", "relations", "adapt"},
    "config": _LEARN,
    "store": _LEARN | {"config"},
    "runtime": _LEARN | {"config", "store"},
    "evaluation": _LEARN | {"solver", "config", "store", "runtime", "report"},
    "report": _BASE,
    "pages": _BASE | {"report"},
    "experiment": _LEARN
    | {"solver", "config", "store", "runtime", "evaluation", "report", "pages"},
    "cli": set(),  # every part: filled below
}
ALLOWED_IMPORTS["cli"] = set(ALLOWED_IMPORTS) - {"cli"}
#: The layers that run without JAX (pandas, matplotlib): what they may never import.
NO_JAX = ("report", "pages")

#: Where a function may import coadapt or JAX (each such import says why in a comment): the
#: laziness that buys start-up time. Everywhere else, imports sit at the top of the module.
LAZY_IMPORTS = {
    "__init__.py": "`import coadapt` starts no JAX (workers set their XLA flags first)",
    "env/__init__.py": "the PettingZoo wrapper loads gymnasium and pettingzoo only when used",
    "cli/": "a command imports only what it runs",
    "runtime/engines.py": "the worker entry point: XLA's flags are set before JAX is imported",
    "runtime/jax_cache.py": "the compile cache is set up before JAX is imported",
    "runtime/jobs.py": "the leaf that scripts import before JAX: it imports JAX only if asked",
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(SRC.rglob("*.py"))}


def _imports(path: Path, source: str | None = None) -> Iterator[tuple[ast.stmt, list[str]]]:
    """Every import statement of the module at ``path`` (its text: ``source``, or the file's),
    wherever it sits (top level, a function, ``if TYPE_CHECKING``), with the dotted names it
    imports, relative ones resolved."""
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    package = parts[:-1]  # a module's package; an __init__'s own package
    text = path.read_text() if source is None else source
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            yield node, [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            start = package[: len(package) - node.level + 1] if node.level else []
            base = ".".join(start + (node.module.split(".") if node.module else []))
            yield node, [f"{base}.{alias.name}" for alias in node.names]


def _coadapt_imports(path: Path, source: str | None = None) -> set[str]:
    """The top-level parts of coadapt that the module at ``path`` imports, however spelled:
    absolute, ``from coadapt import x``, relative, or inside a function."""
    found = set()
    for _, names in _imports(path, source):
        for name in names:
            parts = name.split(".")
            if parts[0] == "coadapt" and len(parts) > 1:
                found.add(parts[1])
    return found


def _module_graph() -> dict[str, set[str]]:
    """Module -> the coadapt modules it imports (each name resolved to the deepest module that
    exists: ``from coadapt.env import core`` is ``coadapt.env.core``, ``from coadapt.env.core
    import step`` is ``coadapt.env.core`` too)."""
    graph: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        edges = set()
        for _, imported in _imports(path):
            for target in imported:
                while target and target not in MODULES:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges.add(target)
        graph[name] = edges
    return graph


def find_cycle(graph: Mapping[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` (its nodes in order, the first repeated at the end), or None."""
    done: set[str] = set()
    path: list[str] = []
    on_path: set[str] = set()

    def visit(node: str) -> list[str] | None:
        path.append(node)
        on_path.add(node)
        for target in sorted(graph.get(node, ())):
            if target in on_path:
                return path[path.index(target) :] + [target]
            if target not in done:
                cycle = visit(target)
                if cycle:
                    return cycle
        path.pop()
        on_path.discard(node)
        done.add(node)
        return None

    for node in sorted(graph):
        if node not in done:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_no_module_imports_itself_back() -> None:
    """The modules' import graph, with every import counted (inside functions and under
    ``TYPE_CHECKING`` too), has no cycle."""
    cycle = find_cycle(_module_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_the_cycle_check_sees_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    # A function-level import is an edge too.
    module = SRC / "learn" / "replay.py"
    names = [n for _, ns in _imports(module, "def f():\n    from . import trainer") for n in ns]
    assert names == ["coadapt.learn.trainer"]


def test_the_layers_themselves_have_no_cycle() -> None:
    assert find_cycle(ALLOWED_IMPORTS) is None


def test_each_layer_imports_only_the_layers_below_it() -> None:
    offenders = []
    for path in MODULES.values():
        rel = path.relative_to(SRC)
        part = rel.parts[0].removesuffix(".py")
        if part in ("__init__", "__main__"):
            continue
        assert part in ALLOWED_IMPORTS, f"{rel}: a new part of the package; give it a layer"
        bad = _coadapt_imports(path) - ALLOWED_IMPORTS[part] - {part}
        if bad:
            offenders.append(f"{rel} imports coadapt.{', coadapt.'.join(sorted(bad))}")
    assert not offenders, offenders


def test_the_import_rule_sees_every_spelling() -> None:
    module = SRC / "learn" / "replay.py"
    spellings = {
        "from coadapt import report": {"report"},
        "def f():\n    from ..experiment import run": {"experiment"},
        "from . import networks": {"learn"},
        "import coadapt.cli.train_cmd as t": {"cli"},
        "from .. import errors": {"errors"},
        "if TYPE_CHECKING:\n    from coadapt.config.model import ExperimentConfig": {"config"},
        "import numpy": set(),
    }
    for code, expected in spellings.items():
        assert _coadapt_imports(module, code) == expected, code


def test_the_report_layers_import_neither_jax_nor_the_jax_layers() -> None:
    modules = sorted(_module_name(p) for part in NO_JAX for p in (SRC / part).glob("*.py"))
    jax_layers = tuple(f"coadapt.{part}" for part in ALLOWED_IMPORTS if part not in _BASE)
    jax_layers = tuple(name for name in jax_layers if name.split(".")[1] not in NO_JAX)
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in modules)
        + "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax')"
        f" or m.startswith({jax_layers!r}))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "", result.stdout


#: What a worker process (it unpickles its task from the engines) and the command line (before
#: it sets up the compile cache) import before JAX: none of it may import JAX, or a worker's
#: XLA flags come too late.
BEFORE_JAX = (
    "coadapt",
    "coadapt.cli",
    "coadapt.runtime.engines",
    "coadapt.runtime.jax_cache",
    "coadapt.runtime.jobs",
    "coadapt.runtime.ray_engine",
    "coadapt.runtime.worker_events",
)


def test_the_worker_entry_point_and_the_command_line_import_no_jax() -> None:
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in BEFORE_JAX)
        + "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib'))))\n"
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
    }
    assert not long, f"split these by concept: {long}"


def test_no_package_folder_holds_too_much_of_its_own() -> None:
    """Each package folder holds one concept: at most 12 modules and 2,700 lines of its own."""
    big = {}
    for folder in sorted({p.parent for p in SRC.rglob("__init__.py")}):
        own = sorted(folder.glob("*.py"))
        lines = sum(len(p.read_text().splitlines()) for p in own)
        if len(own) > MAX_PACKAGE_MODULES or lines > MAX_PACKAGE_LINES:
            big[str(folder.relative_to(SRC.parent))] = (len(own), lines)
    assert not big, f"split these by concept, (modules, lines): {big}"


def _function_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, imported name)`` of every import of coadapt or JAX inside a function."""
    found = set()
    for function in ast.walk(ast.parse(path.read_text())):
        if not isinstance(function, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        for node in ast.walk(function):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            for _, names in _imports(path, ast.unparse(node)):
                for name in names:
                    if name.split(".")[0] in ("coadapt", "jax", "jaxlib", "flax", "optax"):
                        found.add((node.lineno, name))
    return sorted(found)


def test_imports_sit_at_the_top_but_where_laziness_buys_start_up_time() -> None:
    offenders = []
    for path in MODULES.values():
        rel = path.relative_to(SRC).as_posix()
        if any(rel == place or rel.startswith(place) for place in LAZY_IMPORTS if place):
            continue
        offenders += [f"{rel}:{line} imports {name}" for line, name in _function_imports(path)]
    assert not offenders, offenders


def _readme_map() -> dict[str, str]:
    """docs/architecture.md's "Layout of the code" block under ``src/coadapt/``: text per top
    entry (the README links to it)."""
    readme = (SRC.parents[1] / "docs" / "architecture.md").read_text()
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


def test_the_map_of_the_code_matches_the_tree() -> None:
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
    assert not missing, f"docs/architecture.md's map of the code does not name: {missing}"
    assert not stale, (
        f"docs/architecture.md's map of the code names files that do not exist: {stale}"
    )


#: The single-thread XLA flags have one home; every script, benchmark and test imports it.
XLA_HOME = SRC / "runtime" / "jobs.py"


def test_the_single_thread_xla_flags_are_spelled_once() -> None:
    root = SRC.parents[1]
    spelled = sorted(
        str(p.relative_to(root))
        for folder in ("src", "tests", "benchmarks", "studies")
        for p in (root / folder).rglob("*.py")
        if p != XLA_HOME
        and "xla_cpu_multi_thread_eigen" in p.read_text()
        and p != Path(__file__).resolve()
    )
    assert "xla_cpu_multi_thread_eigen" in XLA_HOME.read_text()
    assert not spelled, f"import coadapt.runtime.jobs.SINGLE_THREAD_XLA instead: {spelled}"
