"""Text layouts: parsing, every error message, and the shipped presets."""

from __future__ import annotations

import re

import pytest

from coadapt.env import core
from coadapt.env.layouts import (
    PAPER,
    PRESET_MAX_STEPS,
    PRESETS,
    Layout,
    default_max_steps,
    get_layout,
    parse_layout,
)
from coadapt.errors import CoadaptError


def test_parse_the_paper_layout() -> None:
    layout = parse_layout(PAPER, name="paper")
    assert (layout.height, layout.width) == (4, 4)
    # Agents in the central 2x2 block, in digit order; resources in the corners, row-major.
    assert layout.agent_starts == ((1, 1), (1, 2), (2, 1), (2, 2))
    assert layout.resources == ((0, 0), (0, 3), (3, 0), (3, 3))
    assert layout.n_agents == 4 and layout.n_resources == 4


def test_digits_give_agent_order_not_reading_order() -> None:
    layout = parse_layout("1.*\n.0.\n*.2")
    assert layout.agent_starts == ((1, 1), (0, 0), (2, 2))
    assert layout.resources == ((0, 2), (2, 0))


def test_surrounding_blank_lines_spaces_and_crlf_are_ignored() -> None:
    layout = parse_layout("\n  0.*  \r\n  ..1\r\n\n")
    assert (layout.height, layout.width) == (2, 3)
    assert layout.agent_starts == ((0, 0), (1, 2)) and layout.resources == ((0, 2),)


def test_one_row_layout() -> None:
    layout = get_layout("0*1")
    assert (layout.height, layout.width, layout.n_agents) == (1, 3, 2)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_parse_and_round_trip(name: str) -> None:
    layout = get_layout(name)
    assert layout.name == name
    assert layout.to_text() == PRESETS[name]
    assert parse_layout(layout.to_text()) == Layout(
        layout.height, layout.width, layout.agent_starts, layout.resources
    )
    assert default_max_steps(name) == PRESET_MAX_STEPS[name]
    params = core.make_params(name)
    assert params.max_steps == PRESET_MAX_STEPS[name]
    assert params.obs_dim == 2 * layout.n_agents + layout.n_resources


def test_paper_preset_is_the_papers_world() -> None:
    layout = get_layout("paper")
    assert (layout.height, layout.width, layout.n_agents, layout.n_resources) == (4, 4, 4, 4)
    assert default_max_steps("paper") == 25


def test_custom_layouts_default_to_25_steps() -> None:
    assert default_max_steps(parse_layout("0*")) == 25
    assert core.make_params("0*").max_steps == 25
    assert core.make_params("0*", max_steps=3).max_steps == 3


def test_get_layout_passes_a_layout_through() -> None:
    layout = parse_layout("0*")
    assert get_layout(layout) is layout


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0.*\n..", "row 1 has 2 cells but row 0 has 3"),
        ("0.*\n...\n....", "row 2 has 4 cells but row 0 has 3"),
        ("0.*\n.x.", "row 1, column 1: unknown cell 'x'"),
        ("0#*", "row 0, column 1: unknown cell '#'"),
        ("0.*\n. 1", "row 1, column 1: unknown cell ' '"),
        ("0.*\n..0", "row 1, column 2: agent digit 0 appears twice"),
        ("0.*\n.2.", "agent digit 1 is missing"),
        ("1.*", "agent digit 0 is missing"),
        ("..*\n...", "it has no agents"),
        ("0..\n..1", "it has no resources"),
        ("", "it is empty"),
        ("\n\n", "it is empty"),
    ],
)
def test_parse_errors_name_the_place_and_the_problem(text: str, message: str) -> None:
    with pytest.raises(CoadaptError, match=re.escape(message)) as error:
        parse_layout(text, name="mine")
    assert "layout 'mine'" in str(error.value)
    assert "\n" not in str(error.value)


def test_one_row_without_resources_says_so() -> None:
    with pytest.raises(CoadaptError, match="no resources"):
        get_layout("01")


def test_non_ascii_digit_is_a_clear_error() -> None:
    try:
        parse_layout("0²*")
    except CoadaptError as error:
        assert "row 0, column 1" in str(error)
    except ValueError as error:
        raise AssertionError(f"bare ValueError: {error}") from error
    else:
        raise AssertionError("'²' was accepted as an agent")


def test_unknown_preset_lists_the_presets() -> None:
    with pytest.raises(CoadaptError, match="unknown layout 'nope'") as error:
        get_layout("nope")
    for name in PRESETS:
        assert name in str(error.value)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"height": 0, "width": 2, "agent_starts": ((0, 0),), "resources": ((0, 1),)}, "1x1"),
        ({"height": 2, "width": 2, "agent_starts": (), "resources": ((0, 1),)}, "no agents"),
        ({"height": 2, "width": 2, "agent_starts": ((0, 0),), "resources": ()}, "no resources"),
        (
            {"height": 2, "width": 2, "agent_starts": ((2, 0),), "resources": ((0, 1),)},
            "agent cell (2, 0) lies outside the 2x2 grid",
        ),
        (
            {"height": 2, "width": 2, "agent_starts": ((0, 0),), "resources": ((0, -1),)},
            "resource cell (0, -1) lies outside the 2x2 grid",
        ),
        (
            {"height": 2, "width": 2, "agent_starts": ((0, 0), (0, 0)), "resources": ((1, 1),)},
            "two agents start on the same cell",
        ),
        (
            {"height": 2, "width": 2, "agent_starts": ((0, 0),), "resources": ((1, 1), (1, 1))},
            "two resources share a cell",
        ),
    ],
)
def test_layout_validation(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(CoadaptError, match=re.escape(message)):
        Layout(**kwargs)  # type: ignore[arg-type]
