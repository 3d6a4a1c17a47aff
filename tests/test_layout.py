"""The package's shape: the report layer never imports JAX, no source file is too long."""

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


def test_the_core_layers_import_nothing_above_them() -> None:
    """The dependency rule of docs/architecture.md: env, relations, adapt and learn never
    import the experiment or report layers."""
    import re

    offenders = []
    for folder in ("env", "adapt", "learn"):
        for path in (SRC / folder).rglob("*.py"):
            text = path.read_text()
            if re.search(r"^\s*(from|import) coadapt\.(experiment|report|cli)", text, re.M):
                offenders.append(str(path.relative_to(SRC)))
    relations = (SRC / "relations.py").read_text()
    if re.search(r"^\s*(from|import) coadapt\.(experiment|report|cli)", relations, re.M):
        offenders.append("relations.py")
    assert not offenders, offenders
