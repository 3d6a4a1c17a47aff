"""The docs' Python snippets: valid Python, and any that trains does so under a main guard.

Training with more than one shard spawns worker processes, and each imports the main module
again; a script that calls ``coadapt.train`` at its top level would start training again in
every worker (Python refuses it during bootstrapping). The snippets users paste into a file
must carry the guard.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TRAINING_CALLS = {"train", "run_experiment", "run_sweep"}


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def unguarded_training_calls(source: str) -> list[str]:
    """Names of the training calls outside an ``if __name__ == "__main__":`` block."""
    found: list[str] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            return
        if isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else None
            name = node.func.id if isinstance(node.func, ast.Name) else name
            if name in TRAINING_CALLS:
                found.append(name)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(source))
    return found


def test_the_checker_sees_an_unguarded_call_and_accepts_a_guarded_one() -> None:
    assert unguarded_training_calls("import coadapt\nr = coadapt.train(c)\n") == ["train"]
    guarded = 'if __name__ == "__main__":\n    run_experiment(c, "out")\n'
    assert unguarded_training_calls(guarded) == []


def test_every_python_snippet_parses_and_trains_only_under_a_main_guard() -> None:
    blocks = {(path.name, i): code for path in DOCS for i, code in enumerate(python_blocks(path))}
    assert ("README.md", 0) in blocks  # the README's API example is found
    for where, code in blocks.items():
        assert unguarded_training_calls(code) == [], where


def test_the_readmes_quick_start_runs() -> None:
    """Its env lines run as written (its guarded training is `coadapt.train`, tested elsewhere)."""
    namespace: dict = {"__name__": "readme"}  # not "__main__": the guard skips the training
    exec(compile(python_blocks(ROOT / "README.md")[0], "README.md", "exec"), namespace)
    assert namespace["rewards"].shape == (4,)
    assert not bool(namespace["terminated"]) and not bool(namespace["truncated"])
    assert callable(namespace["coadapt"].load_config) and callable(namespace["coadapt"].train)
