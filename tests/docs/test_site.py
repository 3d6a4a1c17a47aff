"""The documentation site builds strictly (`make docs`): every page, link and docstring."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_site_builds_in_strict_mode_with_the_api_reference(tmp_path: Path) -> None:
    site = tmp_path / "site"
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    api = (site / "api" / "index.html").read_text()
    # mkdocstrings rendered the docstrings, not just the page's own text.
    assert "MalfunctionTrigger" in api and "Decides <em>that</em> a malfunction" in api
    assert (site / "adaptation" / "index.html").is_file()
