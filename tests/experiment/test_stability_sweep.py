"""The shipped stability ablation (docs/stability.md): one change per scenario."""

from coadapt.config.paper import paper_departures
from coadapt.experiment.sweep.spec import load_sweep

#: Each literal-protocol variant and the keys it changes: one idea each (episode batches also
#: set m = 1; epsilon in steps names its length, 50,000 steps, which is the default).
LITERAL_VARIANTS = {
    "literal-huber": {("learning", "loss")},
    "literal-clip10": {("learning", "grad_clip_norm")},
    "literal-double-q": {("learning", "double_q")},
    "literal-polyak": {("learning", "target_tau")},
    "literal-timeout-terminal": {("learning", "truncation")},
    "literal-episode-batches": {("learning", "sample_unit"), ("learning", "updates_per_episode")},
    "literal-eps-in-steps": {("exploration", "unit")},
    "literal-lr1e-4": {("learning", "lr")},
}


def test_each_scenario_changes_one_thing_from_the_literal_protocol():
    sweep = load_sweep("stability")
    cells = {cell.scenario: cell.config for cell in sweep.cells}
    literal = cells.pop("paper-literal")
    # The paper's text to the letter, but for the length: the before-phase only.
    assert [row[0] for row in paper_departures(literal)] == ["episodes"]
    assert literal.malfunctions == () and literal.episodes == 5000 and literal.seeds == 10
    assert cells.pop("default").learning.adam_eps == 3.0
    # The dose-response around the default changes Adam's eps alone.
    for name, eps in (("adam-eps-1", 1.0), ("adam-eps-10", 10.0)):
        neighbour = cells.pop(name)
        assert neighbour.learning.adam_eps == eps
        same = neighbour.model_copy(update={"learning": literal.learning, "name": literal.name})
        assert same == literal, name
    base = literal.model_dump()
    for name, config in cells.items():
        dump = config.model_dump()
        # Top-level keys (episodes, seeds, malfunctions, ...) count as changes too.
        changed = {
            (key,)
            for key, value in dump.items()
            if key != "name" and not isinstance(value, dict)
            if base[key] != value
        } | {
            (section, key)
            for section, values in dump.items()
            if isinstance(values, dict)
            for key, value in values.items()
            if base[section][key] != value
        }
        assert changed == LITERAL_VARIANTS[name], name
        assert config.algorithms == ("vdn",)
    assert set(cells) == set(LITERAL_VARIANTS)


def test_the_qmix_sweep_changes_one_thing_from_the_presets():
    sweep = load_sweep("qmix-stability")
    cells = {cell.scenario: cell.config for cell in sweep.cells}
    default = cells.pop("default")
    assert default.algorithms == ("qmix",) and default.learning.adam_eps == 3.0
    assert default.malfunctions == () and default.trigger.mode == "off"
    assert (default.seeds, default.episodes) == (4, 10_000)
    expected = {
        "adam-eps-30": {"adam_eps": 30.0},
        "lr-1e-4": {"lr": 1e-4},
        "clip10": {"grad_clip_norm": 10.0},
        "double-q": {"double_q": True},
    }
    assert set(cells) == set(expected)
    for name, change in expected.items():
        learning = default.learning.model_copy(update=change)
        same = cells[name].model_copy(update={"name": default.name})
        assert same == default.model_copy(update={"learning": learning}), name
