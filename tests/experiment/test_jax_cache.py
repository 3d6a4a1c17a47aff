"""The compile cache's folder, and `coadapt cache info|clear` (which removes only JAX's files)."""

from __future__ import annotations

from pathlib import Path

import pytest

from coadapt.experiment import jax_cache
from tests.helpers import coadapt


def test_the_cache_folder_follows_jax_then_coadapt_then_xdg(monkeypatch, tmp_path):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.delenv(jax_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jax_cache.cache_dir() == tmp_path / "xdg" / "coadapt" / "jax"
    monkeypatch.setenv(jax_cache.ENV, str(tmp_path / "mine"))
    assert jax_cache.cache_dir() == tmp_path / "mine"
    for off in ("off", "0", "OFF", "none"):
        monkeypatch.setenv(jax_cache.ENV, off)
        assert jax_cache.cache_dir() is None
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert jax_cache.cache_dir() == tmp_path / "jax"


@pytest.fixture
def cache_env(cli_env: dict, tmp_path: Path) -> dict:
    env = {k: v for k, v in cli_env.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env[jax_cache.ENV] = str(tmp_path / "cache")
    return env


def test_cache_info_and_clear_remove_only_jax_entries(cache_env, tmp_path):
    folder = tmp_path / "cache"
    folder.mkdir()
    (folder / "jit_chunk-abc-cache").write_bytes(b"x" * 2048)
    (folder / "jit_chunk-abc-atime").write_bytes(b"t")
    (folder / "notes.txt").write_text("the user's own file")
    info = coadapt("cache", "info", env=cache_env)
    assert info.returncode == 0, info.stderr
    assert f"{folder}: 1 compiled programs" in info.stdout
    cleared = coadapt("cache", "clear", env=cache_env)
    assert cleared.returncode == 0, cleared.stderr
    assert "removed 1 compiled programs" in cleared.stdout
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]


def test_cache_off_says_so(cache_env):
    result = coadapt("cache", "clear", env={**cache_env, jax_cache.ENV: "off"})
    assert result.returncode == 0 and "off" in result.stdout
