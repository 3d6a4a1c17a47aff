"""Which defaults differ from the paper's text, as the run report lists them."""

from coadapt.config.load import load_config
from coadapt.config.paper import PAPER_OPEN, PAPER_STATED, paper_departures


def test_the_paper_preset_departs_in_adams_eps_and_the_rearming_rule():
    rows = paper_departures(load_config(preset="paper"))
    assert [r[0] for r in rows] == ["learning.adam_eps", "trigger.rearm"]
    assert rows[0][1] == "3.0" and "1e-08" in rows[0][2]
    assert rows[1][1] == "'converged'" and "'clock'" in rows[1][2]


def test_the_literal_preset_departs_nowhere_and_overrides_are_named():
    assert paper_departures(load_config(preset="paper-literal")) == []
    rows = paper_departures(
        load_config(preset="paper-literal", overrides=["learning.lr=3e-4", "learning.loss=huber"])
    )
    assert [(r[0], r[1]) for r in rows] == [("learning.lr", "0.0003"), ("learning.loss", "'huber'")]


def test_every_listed_key_exists_in_the_config_model():
    config = load_config(preset="paper").model_dump(mode="json")
    for key in [*PAPER_STATED, *PAPER_OPEN]:
        node = config
        for part in key.split("."):
            node = node[part]


def test_a_key_set_twice_takes_its_last_value():
    # As a later command-line option overrides an earlier one (the suite's own FAULT_ARGS do).
    config = load_config(preset="tiny", overrides=["learning.lr=0.01", "learning.lr=0.002"])
    assert config.learning.lr == 0.002
