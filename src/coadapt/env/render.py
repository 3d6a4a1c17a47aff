"""Pictures of the grid world: text frames, RGB frames and animated GIFs (paper, Fig. 1a).

Every renderer reads an :class:`~coadapt.env.core.EnvState`; states come from the one
rollout (:mod:`coadapt.env.rollout`), so this module never repeats the rules. Agents are drawn
in the paper's colours (:func:`coadapt.env.core.agent_color`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from coadapt.env import core, rules
from coadapt.env.malfunctions import describe_device
from coadapt.env.rollout import Trajectory, episode_states, plan_policy, rollout
from coadapt.errors import UserError

# GIFs are written by the one io layer (atomic, with the mode a plain open gives).
from coadapt.io import write_gif as write_gif

#: Text marks: an unconsumed resource, a consumed one (still a safe spot) and an empty cell.
RESOURCE_MARK, CONSUMED_MARK, EMPTY_MARK = "*", "o", "."

_ANSI_RESET = "\x1b[0m"
_BACKGROUND = (255, 255, 255)
_GRID_LINE = (170, 170, 170)
_RESOURCE_FILL = (255, 200, 40)
_RESOURCE_EDGE = (150, 110, 0)
_CONSUMED_FILL = (215, 215, 215)
_CONSUMED_EDGE = (140, 140, 140)
_MALFUNCTION_MARK = (200, 0, 0)
_OUTLINE = (25, 25, 25)


@jax.jit
def _replay(key: jax.Array, params: core.EnvParams, plan: jax.Array) -> Trajectory:
    """A plan's episode; params are an argument, so layouts of one shape and any malfunction
    assignment share a compilation."""
    return rollout(key, params, plan_policy(plan))


def _hex_to_rgb(color: str) -> tuple[int, int, int]:
    text = color.lstrip("#")
    return int(text[0:2], 16), int(text[2:4], 16), int(text[4:6], 16)


def _cells(params: core.EnvParams, state: core.EnvState) -> list[list[str]]:
    """The grid as one mark per cell; agents are drawn over resources."""
    grid = [[EMPTY_MARK] * params.width for _ in range(params.height)]
    consumed = np.asarray(state.consumed)
    for (r, c), done in zip(np.asarray(params.resources).tolist(), consumed, strict=True):
        grid[r][c] = CONSUMED_MARK if done else RESOURCE_MARK
    for k, (r, c) in enumerate(np.asarray(state.positions).tolist()):
        grid[r][c] = str(k)
    return grid


def status_line(params: core.EnvParams, state: core.EnvState) -> str:
    """``step t/T | resources left u/R`` plus any malfunctions, e.g. ``| agent_3 immobile``."""
    left = int((~np.asarray(state.consumed)).sum())
    parts = [
        f"step {int(state.time)}/{params.max_steps}",
        f"resources left {left}/{params.n_resources}",
    ]
    parts += [f"{agent} {text}" for agent, text in describe_device(params.malfunctions).items()]
    return " | ".join(parts)


def render_text(params: core.EnvParams, state: core.EnvState, color: bool = False) -> str:
    """The grid, one character per cell, then a status line.

    Agents are their digit (coloured and bold in the paper colours when ``color``; a
    malfunctioning agent is also underlined), unconsumed resources ``*``, consumed resource
    cells ``o`` (they stay safe spots) and empty cells ``.``. At reset, the grid lines equal the
    layout's text form (:meth:`coadapt.env.layouts.Layout.to_text`).
    """
    grid = _cells(params, state)
    broken = describe_device(params.malfunctions)
    if color:
        for k, (r, c) in enumerate(np.asarray(state.positions).tolist()):
            red, green, blue = _hex_to_rgb(core.agent_color(k))
            underline = ";4" if f"agent_{k}" in broken else ""
            grid[r][c] = f"\x1b[1{underline};38;2;{red};{green};{blue}m{k}{_ANSI_RESET}"
    lines = ["".join(row) for row in grid]
    lines.append(status_line(params, state))
    return "\n".join(lines)


@lru_cache(maxsize=16)
def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def _text_color(fill: tuple[int, int, int]) -> tuple[int, int, int]:
    """Black on light colours (the paper's green), white on dark ones (its blue)."""
    luminance = 0.299 * fill[0] + 0.587 * fill[1] + 0.114 * fill[2]
    return (0, 0, 0) if luminance > 150 else (255, 255, 255)


def render_rgb(params: core.EnvParams, state: core.EnvState, cell_px: int = 48) -> np.ndarray:
    """An ``(H * cell_px, W * cell_px, 3)`` uint8 picture of ``state``.

    Grid lines; resources as gold diamonds (consumed ones grey: a safe spot); agents as
    filled circles in the paper colours with their number; a malfunctioning agent gets a dark
    outline and a red cross in its cell's corner.
    """
    if cell_px < 8:
        raise UserError(f"cell_px must be at least 8 pixels, got {cell_px}")
    height_px, width_px = params.height * cell_px, params.width * cell_px
    image = Image.new("RGB", (width_px, height_px), _BACKGROUND)
    draw = ImageDraw.Draw(image)
    for r in range(params.height + 1):
        y = min(r * cell_px, height_px - 1)
        draw.line([(0, y), (width_px - 1, y)], fill=_GRID_LINE, width=1)
    for c in range(params.width + 1):
        x = min(c * cell_px, width_px - 1)
        draw.line([(x, 0), (x, height_px - 1)], fill=_GRID_LINE, width=1)

    half = cell_px / 2
    consumed = np.asarray(state.consumed)
    for (r, c), done in zip(np.asarray(params.resources).tolist(), consumed, strict=True):
        cx, cy, s = c * cell_px + half, r * cell_px + half, cell_px * 0.42
        diamond = [(cx, cy - s), (cx + s, cy), (cx, cy + s), (cx - s, cy)]
        fill, edge = (_CONSUMED_FILL, _CONSUMED_EDGE) if done else (_RESOURCE_FILL, _RESOURCE_EDGE)
        draw.polygon(diamond, fill=fill, outline=edge, width=max(1, cell_px // 24))

    font = _font(max(8, int(cell_px * 0.45)))
    malfunctioning = describe_device(params.malfunctions)
    for k, (r, c) in enumerate(np.asarray(state.positions).tolist()):
        x0, y0 = c * cell_px, r * cell_px
        fill = _hex_to_rgb(core.agent_color(k))
        radius = cell_px * 0.32
        box = [x0 + half - radius, y0 + half - radius, x0 + half + radius, y0 + half + radius]
        broken = f"agent_{k}" in malfunctioning
        outline_width = max(2, cell_px // 12) if broken else max(1, cell_px // 32)
        draw.ellipse(box, fill=fill, outline=_OUTLINE, width=outline_width)
        draw.text((x0 + half, y0 + half), str(k), fill=_text_color(fill), font=font, anchor="mm")
        if broken:
            # A red cross in the top-right corner, clear of the circle.
            m, s = cell_px * 0.06, cell_px * 0.2
            width = max(2, cell_px // 16)
            x1, y1 = x0 + cell_px - m - s, y0 + m
            draw.line([(x1, y1), (x1 + s, y1 + s)], fill=_MALFUNCTION_MARK, width=width)
            draw.line([(x1, y1 + s), (x1 + s, y1)], fill=_MALFUNCTION_MARK, width=width)
    return np.asarray(image, dtype=np.uint8)


def _action_plan(actions_seq: Any, n_agents: int) -> np.ndarray:
    """``actions_seq`` as a ``(T, n_agents)`` int32 array, with errors for bad input."""
    try:
        array = np.asarray(actions_seq)
    except (TypeError, ValueError) as error:
        raise UserError(
            f"actions must be a list of joint actions of {n_agents} integers 0..4: {error}"
        ) from None
    if array.size and array.dtype.kind not in "iu":  # a float is never cut to a move
        raise UserError(
            f"actions must be a list of joint actions of {n_agents} integers 0..4; got "
            f"{array.dtype} values"
        )
    if array.size == 0:
        return np.zeros((0, n_agents), np.int32)
    if array.ndim != 2 or array.shape[1] != n_agents:
        raise UserError(
            f"actions must have shape (steps, {n_agents}), one action per agent per step; "
            f"got shape {array.shape}"
        )
    if array.min() < 0 or array.max() >= rules.N_ACTIONS:
        raise UserError("actions must be 0 up, 1 down, 2 left, 3 right or 4 idle")
    return array.astype(np.int32)


def rollout_states(params: core.EnvParams, actions_seq: Any, key: jax.Array) -> list[core.EnvState]:
    """The reset state, then the state after each joint action (stops when the episode ends).

    A replay of the plan through the one rollout (:func:`coadapt.env.rollout.rollout`).
    """
    joint = _action_plan(actions_seq, params.n_agents)[: params.max_steps]
    # Padded to the episode's length, so one compilation serves plans of every length.
    padded = np.full((params.max_steps, params.n_agents), rules.IDLE, np.int32)
    padded[: len(joint)] = joint
    trajectory = _replay(key, params, jnp.asarray(padded))
    return episode_states(trajectory)[: len(joint) + 1]


def rollout_frames(params: core.EnvParams, actions_seq: Any, key: jax.Array) -> list[np.ndarray]:
    """RGB frames of :func:`rollout_states`: the start, then one frame per step taken."""
    return [render_rgb(params, state) for state in rollout_states(params, actions_seq, key)]


def rollout_text(
    params: core.EnvParams, actions_seq: Any, key: jax.Array, color: bool = False
) -> list[str]:
    """Text frames of :func:`rollout_states`."""
    return [render_text(params, s, color=color) for s in rollout_states(params, actions_seq, key)]
