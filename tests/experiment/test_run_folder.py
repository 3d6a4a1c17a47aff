"""A run folder's API: refusals, the exact optimum's plumbing, progress and write_outputs."""

from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from rich.console import Console

from coadapt.config import bridge
from coadapt.config.load import load_config
from coadapt.env import rules
from coadapt.errors import CoadaptError
from coadapt.evaluation import optimum, run_analysis
from coadapt.experiment import outputs, run, rundir
from coadapt.report.names import algorithm_pairs
from coadapt.runtime import progress
from coadapt.store import checkpoints, manifest, provenance

TINY = load_config(preset="tiny")


def test_a_nonempty_out_dir_is_refused_without_resume_or_force(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(CoadaptError, match=r"not empty and holds no coadapt run") as info:
        run.run_experiment(TINY, tmp_path, show_progress=False)
    assert "--force" not in str(info.value)  # never advise deleting a folder that is not a run
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]
    with pytest.raises(CoadaptError, match="no config.toml"):
        run.run_experiment(TINY, tmp_path, resume=True, show_progress=False)
    with pytest.raises(CoadaptError, match="exclude each other"):
        run.run_experiment(TINY, tmp_path, resume=True, force=True, show_progress=False)
    with pytest.raises(CoadaptError, match="no manifest.json"):
        run.run_experiment(TINY, tmp_path, force=True, show_progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def _fake_run(folder: Path) -> list[Path]:
    """A run folder as a run leaves it: its files, all listed in its manifest."""
    files = [folder / n for n in ("config.toml", "table.csv", "report.html", "evaluation.csv")]
    files += [folder / "checkpoints" / "vdn" / "seeds-0-1.npz", folder / "figures" / "table.png"]
    for path in files:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("old")
    manifest.record(folder, [*files, folder / "metrics.parquet"])  # listed, not yet written
    return files


def test_the_lock_never_writes_through_a_link_and_a_refusal_leaves_what_it_found(
    tmp_path: Path,
) -> None:
    precious = tmp_path / "precious.txt"
    precious.write_text("mine")
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / manifest.LOCK).symlink_to(precious)
    with pytest.raises(CoadaptError, match="symbolic link; remove it"):
        run.run_experiment(TINY, linked, show_progress=False)
    assert precious.read_text() == "mine"
    assert sorted(p.name for p in linked.iterdir()) == [manifest.LOCK]
    # What the lock made is undone: the lock file in an existing folder, new folders entirely.
    lock, created = manifest.lock_run_folder(tmp_path / "a" / "b")
    lock.release()
    manifest.undo_created(tmp_path / "a" / "b", created)
    assert not (tmp_path / "a").exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    lock, created = manifest.lock_run_folder(kept)
    lock.release()
    manifest.undo_created(kept, created)
    assert list(kept.iterdir()) == []
    # A lock file an earlier run left (its PID, its times) gets back what this lock overwrote.
    earlier = kept / manifest.LOCK
    earlier.write_bytes(b"4242\n\xff")  # a hand-edited one need not even be text
    os.utime(earlier, ns=(10**18, 10**18))
    lock, created = manifest.lock_run_folder(kept)
    assert earlier.read_text() == f"{os.getpid()}\n"  # held: the holder's PID, for a refusal
    manifest.undo_created(kept, created, lock)
    lock.release()
    assert earlier.read_bytes() == b"4242\n\xff" and earlier.stat().st_mtime_ns == 10**18


def test_a_refused_lock_never_removes_the_holders_lock_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    out = tmp_path / "run"
    out.mkdir()
    first = manifest.RunLock(out).acquire()  # another run holds the folder
    real_lexists = os.path.lexists
    # The race: this process looked before the holder made its lock file.
    monkeypatch.setattr(
        os.path, "lexists", lambda p: False if Path(p).name == manifest.LOCK else real_lexists(p)
    )
    with pytest.raises(CoadaptError, match="in use by another coadapt process"):
        manifest.lock_run_folder(out)
    monkeypatch.undo()
    assert (out / manifest.LOCK).is_file()
    with pytest.raises(CoadaptError, match="in use by another coadapt process"):
        manifest.RunLock(out).acquire()  # the holder's lock still holds
    first.release()


def test_force_removes_only_what_the_manifest_lists(tmp_path: Path) -> None:
    files = _fake_run(tmp_path)
    # A write cut short by kill -9 leaves a temp file beside a listed file: the run's own too.
    (tmp_path / "checkpoints" / "vdn" / ".seeds-0-1.npz.a1b2c3d4.tmp").write_text("partial")
    rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    assert list(tmp_path.iterdir()) == []
    # Anything else in the folder: refused, named, and nothing is deleted.
    files = _fake_run(tmp_path)
    (tmp_path / "figures" / "my-plot.png").write_text("mine")
    with pytest.raises(CoadaptError, match=r"holds 'figures/my-plot.png', which no coadapt run"):
        rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    assert all(p.read_text() == "old" for p in files)
    (tmp_path / "figures" / "my-plot.png").unlink()
    # A folder of the user's, even an empty one, is theirs too.
    (tmp_path / "figures" / "drafts").mkdir()
    with pytest.raises(CoadaptError, match=r"holds 'figures/drafts/', which no coadapt run"):
        rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    (tmp_path / "figures" / "drafts").rmdir()
    assert all(p.read_text() == "old" for p in files)


def test_force_refuses_a_folder_it_cannot_read_before_deleting_anything(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    files = _fake_run(tmp_path)
    private = tmp_path / "private"
    private.mkdir()
    (private / "mine.txt").write_text("secret")
    # chmod 000 does not stop root (as CI may run): the refusal of the listing is simulated.
    real_scandir = os.scandir

    def scandir(path=None):  # type: ignore[no-untyped-def]
        if path is not None and Path(path) == private:
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path) if path is not None else real_scandir()

    monkeypatch.setattr(os, "scandir", scandir)
    with pytest.raises(CoadaptError, match=r"cannot read 'private'.*Permission denied"):
        rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    monkeypatch.undo()
    assert all(p.read_text() == "old" for p in files)
    assert (private / "mine.txt").read_text() == "secret"
    # A run folder it may not delete in: refused before the first deletion, not half way.
    (private / "mine.txt").unlink()
    private.rmdir()
    real_access = os.access
    locked = tmp_path / "checkpoints" / "vdn"
    monkeypatch.setattr(
        os, "access", lambda p, mode: False if Path(p) == locked else real_access(p, mode)
    )
    with pytest.raises(CoadaptError, match=r"cannot delete files in .*vdn.*permission denied"):
        rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    assert all(p.read_text() == "old" for p in files)


def _snapshot(folder: Path) -> dict[str, tuple[str, bytes | None, int, int]]:
    """Every entry under ``folder`` (links not followed): its kind, bytes, mode and mtime."""
    found: dict[str, tuple[str, bytes | None, int, int]] = {}
    for root, dirs, names in os.walk(folder):
        for name in [*dirs, *names]:
            path = Path(root) / name
            info = path.lstat()
            kind = "link" if path.is_symlink() else "dir" if path.is_dir() else "file"
            data = path.read_bytes() if kind == "file" else None
            found[path.relative_to(folder).as_posix()] = (
                kind,
                data,
                info.st_mode,
                info.st_mtime_ns,
            )
    return found


def _fail_on(
    monkeypatch: pytest.MonkeyPatch,
    name: str,
    hit: Callable[[str, str], bool],
    error: BaseException,
) -> None:
    """``os.<name>`` (``rename``, ``replace``) raising ``error`` where ``hit(src, dst)``."""
    real = getattr(os, name)

    def patched(src: str, dst: str) -> None:
        if hit(src, dst):
            raise error
        real(src, dst)

    monkeypatch.setattr(os, name, patched)


@pytest.mark.parametrize(
    "stuck", ["report.html", "checkpoints/vdn/seeds-0-1.npz", "config.toml", "checkpoints/vdn"]
)
def test_force_deletes_all_or_nothing_when_one_entry_cannot_be_deleted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stuck: str
) -> None:
    """The issue's case (an immutable file, chattr +i, or another user's in a sticky folder):
    the folder checks pass, the one entry cannot go. Simulated: root ignores permissions."""
    import errno

    files = _fake_run(tmp_path)
    (tmp_path / "checkpoints" / "vdn" / ".seeds-0-1.npz.a1b2c3d4.tmp").write_text("partial")
    (tmp_path / "figures" / "link.png").symlink_to("table.png")  # moved as a link
    manifest.record(tmp_path, [tmp_path / "figures" / "link.png"])
    (tmp_path / manifest.LOCK).write_text("4242\n")
    before = _snapshot(tmp_path)
    blocked = tmp_path / stuck
    denied = PermissionError(errno.EPERM, "Operation not permitted", str(blocked))
    _fail_on(monkeypatch, "rename", lambda src, dst: Path(src) == blocked, denied)
    with pytest.raises(CoadaptError) as info:
        rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"--force: cannot delete {str(blocked)!r} (Operation not permitted)")
    assert "nothing was deleted" in message and "fix its permissions" in message
    assert _snapshot(tmp_path) == before  # the old run whole: no file, folder or stage more or less
    monkeypatch.undo()
    rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    assert [p.name for p in tmp_path.iterdir()] == [manifest.LOCK]  # the lock is kept
    assert all(not p.exists() for p in files)


def test_force_keeps_the_run_whole_when_its_manifest_cannot_be_deleted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    _fake_run(tmp_path)
    before = _snapshot(tmp_path)
    listed = tmp_path / manifest.MANIFEST
    denied = PermissionError(errno.EPERM, "Operation not permitted")
    _fail_on(monkeypatch, "replace", lambda src, dst: Path(dst) == listed, denied)
    with pytest.raises(CoadaptError, match=r"cannot delete '.*manifest\.json' \(Operation not"):
        manifest.clear_run(tmp_path)
    assert _snapshot(tmp_path) == before


def test_force_puts_everything_back_when_interrupted_while_it_moves(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _fake_run(tmp_path)
    before = _snapshot(tmp_path)
    hit = lambda src, dst: Path(src).name == "report.html"  # noqa: E731
    _fail_on(monkeypatch, "rename", hit, KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        manifest.clear_run(tmp_path)
    assert _snapshot(tmp_path) == before


def test_a_staging_folder_a_killed_force_left_is_the_runs_own(tmp_path: Path) -> None:
    """A --force killed between moving the old run away and deleting it (or part way through
    the moves) leaves a staging folder: never the user's file, deleted by the next --force."""
    files = _fake_run(tmp_path)
    stage = tmp_path / f"{manifest.STAGING_PREFIX}k1ll3d_9"
    stage.mkdir()
    os.rename(tmp_path / "table.csv", stage / "0")  # part way through the moves
    (stage / "1").mkdir()  # a run folder moved, with what it held
    (stage / "1" / "seeds-0-1.npz").write_text("old")
    listed = manifest.read_manifest(tmp_path)
    assert listed is not None and manifest.foreign_file(tmp_path, listed) is None
    rundir.check_out_dir(tmp_path, TINY, resume=False, force=True, dry=True)
    assert stage.is_dir()
    rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    assert list(tmp_path.iterdir()) == []
    assert all(not p.exists() for p in files)
    # Killed after the moves: the manifest and the staging folder are all that is left.
    _fake_run(tmp_path)
    stage.mkdir()
    (stage / "0").write_text("old")
    for path in tmp_path.iterdir():
        if path.name not in (manifest.MANIFEST, stage.name):
            os.rename(path, stage / f"moved-{path.name}")
    for resume in (False, True):  # no config.toml: not a run, but its manifest says --force
        with pytest.raises(CoadaptError, match=r"no config\.toml.*--force to finish deleting"):
            rundir.check_out_dir(tmp_path, TINY, resume=resume, force=False)
    rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    assert list(tmp_path.iterdir()) == []
    # A --resume of a run with one leaves it be; only its own name, at the top, is the run's.
    _fake_run(tmp_path)
    (tmp_path / "config.toml").write_text(provenance.config_text(TINY))
    stage.mkdir()
    rundir.check_out_dir(tmp_path, TINY, resume=True, force=False)
    assert stage.is_dir()
    for mine in ("figures/.coadapt-clearing.abcd1234/", ".coadapt-clearing.mine/"):
        (tmp_path / mine).mkdir()
        with pytest.raises(CoadaptError, match=f"holds '{re.escape(mine)}', which no coadapt"):
            rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
        (tmp_path / mine).rmdir()
    (tmp_path / f"{manifest.STAGING_PREFIX}notadir").write_text("mine")  # a file, not a folder
    with pytest.raises(CoadaptError, match=r"holds '\.coadapt-clearing\.notadir', which no"):
        rundir.check_out_dir(tmp_path, TINY, resume=False, force=True)
    assert stage.is_dir() and (tmp_path / "config.toml").is_file()


def test_resume_refuses_a_folder_at_report_html_before_training(tmp_path: Path) -> None:
    """The run's outputs end with report.html: a folder there is refused up front, not after
    the whole training."""
    (tmp_path / "config.toml").write_text(provenance.config_text(TINY))
    (tmp_path / "report.html").mkdir()
    with pytest.raises(CoadaptError, match=r"report\.html' is a folder, not a report file; remove"):
        rundir.check_out_dir(tmp_path, TINY, resume=True, force=False)
    (tmp_path / "report.html").rmdir()
    rundir.check_out_dir(tmp_path, TINY, resume=True, force=False)


def test_resume_refuses_a_folder_of_another_config(tmp_path: Path) -> None:
    (tmp_path / "config.toml").write_text(provenance.config_text(TINY))
    other = load_config(preset="tiny", overrides=["episodes=400", "learning.lr=0.01"])
    with pytest.raises(CoadaptError, match=r"another config \(episodes: 300 -> 400; learning"):
        run.run_experiment(other, tmp_path, resume=True, show_progress=False)
    # The name and the [run] section do not change results: resuming with them is fine.
    same = load_config(preset="tiny", overrides=["name='renamed'", "run.chunk_episodes=25"])
    rundir.check_out_dir(tmp_path, same, resume=True, force=False)


def test_config_text_loads_back_to_the_same_config(tmp_path: Path) -> None:
    config = load_config(
        preset="paper",
        overrides=["relations.before='support:agent_1@0.5'", "malfunctions=[]", "seeds=3"],
    )
    (tmp_path / "config.toml").write_text(provenance.config_text(config))
    assert provenance.read_run_config(tmp_path) == config


def test_config_toml_names_what_decides_a_runs_bits(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The machine line: the CPU, the ISA extensions XLA can use, JAX's versions, XLA_FLAGS."""
    from importlib import metadata

    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX")
    (line,) = [x for x in provenance.config_text(TINY).splitlines() if x.startswith("# machine: ")]
    fields = dict(part.split(": ", 1) for part in line.removeprefix("# machine: ").split("; "))
    assert fields["jax"] == metadata.version("jax")
    assert fields["jaxlib"] == metadata.version("jaxlib")
    assert fields["XLA_FLAGS"] == "--xla_cpu_max_isa=AVX"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        flags = set(cpuinfo.read_text().split("\n\n")[0].split("flags", 1)[1].split())
        assert set(fields["cpu flags"].split()) == flags & set(provenance.ISA_FLAGS)


def test_algorithm_pairs_put_each_base_next_to_its_ca_variant() -> None:
    assert algorithm_pairs(["vdn", "ca-vdn"]) == [("vdn", "ca-vdn")]
    assert algorithm_pairs(["ca-qmix", "iql", "qmix", "ca-vdn"]) == [
        ("qmix", "ca-qmix"),
        ("iql",),
        ("ca-vdn",),
    ]


def test_the_host_schedule_of_a_config_counts_its_training_episodes() -> None:
    """The bridge to env.malfunctions.HostSchedule (tested there): the config's entries,
    agents and training length."""
    config = load_config(
        preset="tiny",
        overrides=[
            "malfunctions=[{agent='agent_3', type='immobile', episode=150},"
            " {agent='agent_1', type='one-way:up', episode=100},"
            " {agent='agent_3', type='none', episode=200}]"
        ],
    )
    host = bridge.host_schedule(config)
    assert host.first_malfunction() == 100
    assert host.in_force(99) == {}
    assert host.in_force(160) == {"agent_3": "immobile", "agent_1": "one-way:up"}
    assert host.at_end() == {"agent_1": "one-way:up"}
    healthy = load_config(preset="tiny", overrides=["malfunctions=[]"])
    assert bridge.host_schedule(healthy).first_malfunction() is None


class _FakeSolver:
    """Records the instances the pipeline asks for; returns per-agent returns by malfunction."""

    def __init__(self) -> None:
        self.calls: list[np.ndarray] = []

    def __call__(self, params: object, weights: object = None, **budget: object) -> SimpleNamespace:
        kind = np.asarray(params.malfunctions.kind)  # type: ignore[attr-defined]
        self.calls.append(kind)
        returns = tuple(4.0 if k == rules.IMMOBILE else 6.0 for k in kind)
        return SimpleNamespace(agent_returns=returns)


def test_optimal_returns_solve_the_world_without_and_with_its_malfunction(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from coadapt import solver

    fake = _FakeSolver()
    monkeypatch.setattr(solver, "solve", fake)
    optimum._solve_cached.cache_clear()
    result = optimum.optimal_returns(TINY)
    assert result == {
        "before": {"blue": 6.0, "red": 6.0, "orange": 6.0, "green": 6.0},
        "after": {"blue": 6.0, "red": 6.0, "orange": 6.0, "green": 4.0},
    }
    assert [list(kind) for kind in fake.calls] == [[0, 0, 0, 0], [0, 0, 0, rules.IMMOBILE]]
    # Cached per (layout, malfunctions): another config of the same world solves nothing new.
    assert optimum.optimal_returns(load_config(preset="tiny", overrides=["seeds=5"])) == result
    assert len(fake.calls) == 2
    healthy = load_config(preset="tiny", overrides=["malfunctions=[]"])
    assert optimum.optimal_returns(healthy) == {"before": result["before"]}
    # A stochastic world has no exact optimum; the solver is not even asked.
    erratic = load_config(
        preset="tiny",
        overrides=["malfunctions=[{agent='agent_3', type='erratic:0.3', episode=150}]"],
    )
    assert optimum.optimal_returns(erratic) is None
    assert len(fake.calls) == 2

    def too_large(params: object, weights: object = None, **budget: object) -> None:
        raise CoadaptError("too large for the exact solver")

    monkeypatch.setattr(solver, "solve", too_large)
    optimum._solve_cached.cache_clear()
    assert optimum.optimal_returns(TINY) is None
    optimum._solve_cached.cache_clear()


def test_progress_aggregates_shards_into_one_line_per_tenth() -> None:
    buffer = io.StringIO()
    console = Console(file=buffer, width=200, force_terminal=False)
    config = load_config(preset="tiny", overrides=["seeds=3", "episodes=100", "malfunctions=[]"])
    display = progress.ProgressDisplay(config, [[0, 1], [2]], console=console)
    with display:

        def event(algorithm: str, seeds: list[int], done: int, reward: float) -> None:
            display(
                {"algorithm": algorithm, "seeds": seeds, "episodes_done": done,
                 "episodes_total": 100, "advanced": 50, "team_test_reward": reward}
            )  # fmt: skip

        event("vdn", [0, 1], 50, -100.0)  # seed-weighted: (2 * 50 + 1 * 0) / 3 = 33
        event("vdn", [2], 50, 20.0)  # 50, reward (2 * -100 + 20) / 3 = -60
        event("vdn", [2], 100, 20.0)  # 67: a new tenth
        event("vdn", [0, 1], 100, 24.0)
        display({"algorithm": "vdn"})  # a malformed event is ignored, never raised
    lines = buffer.getvalue().splitlines()
    assert [line.split(" episodes")[0] for line in lines] == [
        "vdn: 33/100",
        "vdn: 50/100",
        "vdn: 67/100",
        "vdn: 100/100",
    ]
    assert lines[0].endswith("team test reward -100.0")
    assert lines[1].endswith("team test reward -60.0")
    assert lines[-1].endswith("team test reward 22.7")


def test_progress_bars_on_a_terminal_show_speed_and_reward() -> None:
    buffer = io.StringIO()
    console = Console(file=buffer, width=160, force_terminal=True, color_system=None)
    config = load_config(preset="tiny", overrides=["episodes=100", "malfunctions=[]"])
    display = progress.ProgressDisplay(config, [[0], [1]], {("vdn", (0,)): 50}, console=console)
    with display:
        assert display.progress.tasks[0].completed == 25  # resumed: shard 0 had 50 of 100
        display(
            {"algorithm": "ca-vdn", "seeds": [1], "episodes_done": 100, "episodes_total": 100,
             "advanced": 50, "team_test_reward": 12.5}
        )  # fmt: skip
        assert display.progress.tasks[1].completed == 50
    text = buffer.getvalue()
    assert "vdn" in text and "ca-vdn" in text
    assert "ep/s" in text and "team test reward 12.5" in text


def test_write_outputs_is_a_function_of_the_results(
    tiny_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The checkpoints' metrics written again give the same metrics.parquet and table.csv."""
    config = provenance.read_run_config(tiny_run)
    results = outputs.results_from_checkpoints(tiny_run, config)
    assert results.algorithms["vdn"].seeds == config.seed_list
    results.wall_seconds = 1.0
    # The exact optimum as the run computed it (the solver itself is tested in tests/env).
    table = pd.read_csv(tiny_run / "table.csv")
    rows = table[(table["algorithm"] == "optimal") & (table["agent"] != "team")]
    optimum = {
        phase: dict(zip(part["agent"], part["mean"], strict=True))
        for phase, part in rows.groupby("phase")
    }
    monkeypatch.setattr(run_analysis, "optimal_returns", lambda _config: optimum)
    out = tmp_path / "again"
    outputs.write_outputs(results, out)
    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "metrics.parquet").drop(columns="relation_row"),
        pd.read_parquet(tiny_run / "metrics.parquet").drop(columns="relation_row"),
    )
    assert (out / "table.csv").read_text() == (tiny_run / "table.csv").read_text()
    assert json.loads((out / "analysis.json").read_text()) == json.loads(
        (tiny_run / "analysis.json").read_text()
    )
    assert provenance.read_run_config(out) == provenance.read_run_config(tiny_run)
    for stem in ("curves-vdn-ca-vdn", "detections", "table"):
        assert (out / "figures" / f"{stem}.png").is_file()
    assert "1.0 s" in (out / "report.html").read_text()  # the run time comes from the results


def _fake_checkpoint(
    out: Path, config: object, algorithm: str, seeds: list[int], done: int
) -> None:
    import jax

    from coadapt.config.bridge import state_template

    # A state of the trainer's shapes (zeros): resume checks every leaf against it.
    template = state_template(config, algorithm, seeds)[1]  # type: ignore[arg-type]
    leaves = [np.zeros(x.shape, x.dtype) for x in jax.tree_util.tree_leaves(template)]
    meta = {
        "fingerprint": checkpoints.config_fingerprint(config),  # type: ignore[arg-type]
        "algorithm": algorithm,
        "seeds": seeds,
        "episodes_done": done,
        "n_leaves": len(leaves),
    }
    path = checkpoints.shard_checkpoint_path(out / "checkpoints", algorithm, seeds)
    # Its metrics inline, as a forked or resumed shard's first save holds them.
    checkpoints.save_checkpoint(path, meta, leaves, {"loss": np.zeros((done, len(seeds)))})


def test_resume_keeps_the_seed_sharding_of_the_checkpoints(tmp_path: Path) -> None:
    config = load_config(preset="tiny", overrides=["seeds=4"])
    _fake_checkpoint(tmp_path, config, "vdn", [0, 1], 100)
    _fake_checkpoint(tmp_path, config, "ca-vdn", [2, 3], 50)
    assert rundir.resume_point(tmp_path, config, 2) == (
        2,
        {("vdn", (0, 1)): 100, ("ca-vdn", (2, 3)): 50},
    )
    # Asked for 3 workers, it keeps the 2 shards the checkpoints were written for.
    assert rundir.resume_point(tmp_path, config, 3)[0] == 2
    with pytest.raises(CoadaptError, match="trained only 100 of 300 episodes"):
        outputs.results_from_checkpoints(tmp_path, config)
    _fake_checkpoint(tmp_path, config, "vdn", [0, 0], 10)  # another split of the seeds
    with pytest.raises(CoadaptError, match="do not split the seeds"):
        rundir.resume_point(tmp_path, config, 2)


def test_resume_refuses_a_checkpoint_of_another_config(tmp_path: Path) -> None:
    other = load_config(preset="tiny", overrides=["learning.lr=0.01"])
    _fake_checkpoint(tmp_path, other, "vdn", [0, 1], 100)
    with pytest.raises(CoadaptError, match=r"seeds-0-1\.npz.*another config"):
        rundir.resume_point(tmp_path, TINY, 1)


def test_an_unreadable_checkpoint_is_never_advised_deleted(tmp_path: Path) -> None:
    import errno

    sound = tmp_path / "seeds-0-0.npz"
    denied = PermissionError(errno.EACCES, "Permission denied", str(sound))
    message = str(checkpoints._unreadable(sound, denied, "checkpoint", "delete it"))
    assert "(permission denied); fix its permissions" in message and "delete" not in message
    torn = str(checkpoints._unreadable(sound, ValueError("torn"), "checkpoint", "delete it"))
    assert "corrupt or unreadable (ValueError); delete it" in torn


def test_a_lock_that_is_a_folder_is_named_so(tmp_path: Path) -> None:
    (tmp_path / manifest.LOCK).mkdir()
    with pytest.raises(CoadaptError, match="is a folder, not a file; remove it"):
        manifest.RunLock(tmp_path).acquire()
