"""Text and RGB renderers, GIF writing and rollouts (all through core.reset / core.step)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from coadapt.env import core, render
from coadapt.env.layouts import get_layout
from coadapt.errors import CoadaptError

KEY = jax.random.key(0)
ANSI = re.compile(r"\x1b\[[0-9;]*m")
#: Paper layout: agent_0 left then up onto (0, 0); agent_1 right then up onto (0, 3).
CONSUME_TWO = [[2, 3, 4, 4], [0, 0, 4, 4]]


def paper(malfunctions: dict[str, str] | None = None) -> core.EnvParams:
    return core.make_params("paper", malfunctions=malfunctions)


def start(params: core.EnvParams) -> core.EnvState:
    return core.reset(KEY, params)[1]


def rgb(color: str) -> tuple[int, int, int]:
    return tuple(int(color[i : i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]


def cell(image: np.ndarray, r: int, c: int, px: int) -> np.ndarray:
    return image[r * px : (r + 1) * px, c * px : (c + 1) * px]


def share_of(block: np.ndarray, color: tuple[int, int, int]) -> float:
    return float((block == np.array(color, np.uint8)).all(axis=-1).mean())


# --- text -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper", "wide6", "six-agents"])
def test_text_at_reset_is_the_layout(name: str) -> None:
    params = core.make_params(name)
    lines = render.render_text(params, start(params)).splitlines()
    assert "\n".join(lines[:-1]) == get_layout(name).to_text()
    assert (
        lines[-1]
        == f"step 0/{params.max_steps} | resources left {params.n_resources}/{params.n_resources}"
    )


@pytest.mark.slow
def test_text_after_consumption_marks_safe_spots() -> None:
    params = paper()
    states = render.rollout_states(params, CONSUME_TWO + [[1, 1, 4, 4]], KEY)
    assert render.render_text(params, states[2]).splitlines() == [
        "0..1",
        "....",
        ".23.",
        "*..*",
        "step 2/25 | resources left 2/4",
    ]
    # Once they step off, the consumed corners show as safe spots.
    assert render.render_text(params, states[3]).splitlines()[:2] == ["o..o", "0..1"]


def test_status_line_lists_malfunctions() -> None:
    params = paper({"agent_3": "immobile", "agent_1": "one-way:left", "agent_0": "erratic:0.25"})
    status = render.render_text(params, start(params)).splitlines()[-1]
    assert status == (
        "step 0/25 | resources left 4/4 | agent_0 erratic:0.25 | agent_1 one-way:left"
        " | agent_3 immobile"
    )


def test_colour_text_uses_the_paper_colours() -> None:
    params = paper({"agent_3": "immobile"})
    state = start(params)
    plain = render.render_text(params, state)
    coloured = render.render_text(params, state, color=True)
    assert ANSI.sub("", coloured) == plain
    for k in range(4):
        r, g, b = rgb(core.agent_color(k))
        assert f"38;2;{r};{g};{b}m{k}\x1b[0m" in coloured
    assert "\x1b[1;4;38;2;152;230;164m3" in coloured  # the immobile green agent is underlined
    assert "\x1b[1;38;2;10;44;245m0" in coloured  # blue agent_0 is not


# --- RGB --------------------------------------------------------------------------------------


def test_rgb_shape_colours_and_resources() -> None:
    params = paper()
    px = 40
    image = render.render_rgb(params, start(params), cell_px=px)
    assert image.shape == (4 * px, 4 * px, 3) and image.dtype == np.uint8
    for k, (r, c) in enumerate([(1, 1), (1, 2), (2, 1), (2, 2)]):
        # The agent's disc fills a good part of its cell in its paper colour ...
        assert share_of(cell(image, r, c, px), rgb(core.agent_color(k))) > 0.15
        # ... and no other agent's colour appears there.
        for other in range(4):
            if other != k:
                assert share_of(cell(image, r, c, px), rgb(core.agent_color(other))) == 0.0
    for r, c in [(0, 0), (0, 3), (3, 0), (3, 3)]:
        assert share_of(cell(image, r, c, px), render._RESOURCE_FILL) > 0.2
    assert share_of(cell(image, 0, 1, px), render._RESOURCE_FILL) == 0.0
    assert share_of(cell(image, 0, 1, px), render._BACKGROUND) > 0.9


def test_rgb_greys_consumed_resources() -> None:
    params = paper()
    px = 48
    states = render.rollout_states(params, CONSUME_TWO + [[1, 1, 4, 4]], KEY)
    image = render.render_rgb(params, states[-1], cell_px=px)
    for r, c in [(0, 0), (0, 3)]:  # consumed, now empty
        assert share_of(cell(image, r, c, px), render._RESOURCE_FILL) == 0.0
        assert share_of(cell(image, r, c, px), render._CONSUMED_FILL) > 0.2
    for r, c in [(3, 0), (3, 3)]:  # still there
        assert share_of(cell(image, r, c, px), render._RESOURCE_FILL) > 0.2


def test_rgb_marks_malfunctioning_agents_only() -> None:
    px = 48
    healthy = render.render_rgb(paper(), start(paper()), cell_px=px)
    broken = render.render_rgb(paper({"agent_3": "immobile"}), start(paper()), cell_px=px)
    assert share_of(cell(healthy, 2, 2, px), render._MALFUNCTION_MARK) == 0.0
    assert share_of(cell(broken, 2, 2, px), render._MALFUNCTION_MARK) > 0.005
    # Everything outside agent_3's cell is unchanged.
    mask = np.ones(healthy.shape[:2], bool)
    mask[2 * px : 3 * px, 2 * px : 3 * px] = False
    np.testing.assert_array_equal(healthy[mask], broken[mask])
    assert not np.array_equal(healthy, broken)


def test_rgb_rejects_tiny_cells() -> None:
    with pytest.raises(CoadaptError, match="cell_px must be at least 8"):
        render.render_rgb(paper(), start(paper()), cell_px=4)


# --- GIF and rollouts -------------------------------------------------------------------------


@pytest.mark.slow
def test_rollout_frames_follow_core_step_and_stop_at_the_end() -> None:
    params = core.make_params("paper", max_steps=3)
    actions = [[2, 3, 4, 4], [0, 0, 4, 4], [1, 1, 4, 4], [4, 4, 4, 4], [4, 4, 4, 4]]
    frames = render.rollout_frames(params, actions, KEY)
    assert len(frames) == 4  # the start and three steps: truncated at max_steps = 3
    _, state = core.reset(KEY, params)
    expected = [render.render_rgb(params, state)]
    for joint in actions[:3]:
        _, state, *_ = core.step(KEY, state, np.asarray(joint, np.int32), params)
        expected.append(render.render_rgb(params, state))
    for got, want in zip(frames, expected, strict=True):
        np.testing.assert_array_equal(got, want)
    texts = render.rollout_text(params, actions, KEY)
    assert [t.splitlines()[-1].split(" |")[0] for t in texts] == [
        "step 0/3",
        "step 1/3",
        "step 2/3",
        "step 3/3",
    ]


@pytest.mark.slow
def test_rollout_stops_at_termination() -> None:
    params = core.make_params("0*\n1*")
    states = render.rollout_states(params, [[3, 3], [4, 4], [4, 4]], KEY)
    assert len(states) == 2 and bool(np.asarray(states[-1].consumed).all())


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        ([[0, 1, 2]], r"shape \(steps, 4\)"),
        ([0, 1, 2, 3], r"shape \(steps, 4\)"),
        ([[0, 1, 2, 9]], "0 up, 1 down"),
        ([["a", 1, 2, 3]], "list of joint actions"),
    ],
)
def test_rollout_rejects_bad_actions(actions: object, message: str) -> None:
    with pytest.raises(CoadaptError, match=message):
        render.rollout_frames(paper(), actions, KEY)


def test_write_gif(tmp_path: Path) -> None:
    frames = render.rollout_frames(paper(), CONSUME_TWO, KEY)
    path = tmp_path / "sub" / "episode.gif"
    render.write_gif(frames, path, fps=4)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == 3
        assert gif.size == (frames[0].shape[1], frames[0].shape[0])
        assert gif.info["duration"] == 250 and gif.info["loop"] == 0
        gif.seek(2)
        last = np.asarray(gif.convert("RGB"))
    # GIF quantises to a palette; the paper colours are few enough to survive nearly intact.
    assert np.abs(last.astype(int) - frames[2].astype(int)).mean() < 3
    assert os.listdir(path.parent) == ["episode.gif"]


def test_write_gif_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "episode.gif"
    path.write_bytes(b"old")

    def fail(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", fail)
    with pytest.raises(OSError, match="disk full"):
        render.write_gif([render.render_rgb(paper(), start(paper()))], path)
    assert path.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["episode.gif"]


@pytest.mark.parametrize(
    ("actions", "needle"),
    [
        ([[2.7, 4, 4, 4]], "got float64 values"),  # never cut to 2 (left)
        ([[True, False, True, False]], "got bool values"),  # never 1 (down)
        ([[4, 4, 4]], r"shape \(steps, 4\)"),
        ([[5, 4, 4, 4]], "0 up, 1 down"),
    ],
)
def test_a_replay_refuses_what_is_not_a_joint_action(actions: list, needle: str) -> None:
    with pytest.raises(CoadaptError, match=needle):
        render.rollout_states(core.make_params(), actions, KEY)
