"""The claims about the end of training: recovery to the exact new optimum, the failed agent's
rescue, and the claims a run too short to learn the rescue does not judge."""

from __future__ import annotations

import numpy as np
import pandas as pd

from coadapt.config.load import load_config
from coadapt.evaluation import run_analysis as analysis
from coadapt.report import claims, tables
from coadapt.store.metrics import algorithm_frame

EPISODES, SPLIT = 400, 200
OPTIMUM = {"before": dict.fromkeys(("blue", "red", "orange", "green"), 6.0),
           "after": {"blue": 6.0, "red": 4.0, "orange": 4.0, "green": 6.0}}  # fmt: skip


def _frame(after: dict[str, list[tuple[float, ...]]]) -> pd.DataFrame:
    """Greedy tests every 10 episodes: 6 each before the split, then each seed's given
    per-agent scores, in the production long format."""
    parts = []
    for algorithm, runs in after.items():
        seeds = len(runs)
        test = np.full((EPISODES, seeds, 4), 6.0)
        test[SPLIT:] = np.asarray(runs, float)[None]
        test[np.arange(EPISODES) % 10 != 0] = np.nan
        zeros = np.zeros((EPISODES, seeds))
        metrics = {
            "train_reward": np.nan_to_num(test), "test_reward": test, "epsilon": zeros + 0.05,
            "episode_length": zeros + 3, "team_reward": zeros, "relational_team_reward": zeros,
            "loss": zeros, "malfunctioning": np.zeros((EPISODES, seeds, 4), bool),
            "trigger_fired": np.zeros((EPISODES, seeds), bool),
            "trigger_named": np.zeros((EPISODES, seeds, 4), bool),
            "trigger_acted": np.zeros((EPISODES, seeds, 4), bool),
            "trigger_drop": np.full((EPISODES, seeds, 4), np.nan),
            "relation_weights": np.broadcast_to(np.eye(4), (EPISODES, seeds, 4, 4)).copy(),
        }  # fmt: skip
        parts.append(algorithm_frame(algorithm, list(range(seeds)), metrics))
    return pd.concat(parts, ignore_index=True)


# The paper run's outcome: VDN at 19, green abandoned (-7); CA-VDN at the rescue, 20.
VDN = [(6.0, 14.0, 6.0, -7.0)] * 3 + [(6.0, 6.0, 14.0, -7.0)] * 2
CA_VDN = [(6.0, 4.0, 4.0, 6.0)] * 5


def test_recovery_is_reaching_the_exact_new_optimum_and_the_rescue_is_judged_per_agent():
    table = tables.table_one(_frame({"vdn": VDN, "ca-vdn": CA_VDN}), SPLIT, optimal=OPTIMUM)
    verdicts = claims.verdicts_vs_paper(table, OPTIMUM, failed=["green"])
    recovers, rescues = verdicts[2], verdicts[4]
    # VDN's 19 is within 80% of 20 (the old rule counted it recovered), not within 0.5.
    assert recovers.verdict == "yes" and "VDN team 19.00 vs 19.50" in recovers.evidence
    assert "CA-VDN team 20.00 vs 19.50" in recovers.evidence
    assert rescues.verdict == "yes" and rescues.claim.endswith(
        "rescues the failed green and VDN abandons it"
    )
    assert rescues.numbers == {"vdn.green": -7.0, "ca-vdn.green": 6.0}
    # Swapped, neither holds: VDN does not rescue green, and CA-VDN's 19 is not the optimum.
    swapped = tables.table_one(_frame({"vdn": CA_VDN, "ca-vdn": VDN}), SPLIT, optimal=OPTIMUM)
    verdicts = claims.verdicts_vs_paper(swapped, OPTIMUM, failed=["green"])
    assert verdicts[2].verdict == "no" and verdicts[4].verdict == "no"
    assert [v.at_end for v in verdicts] == [False, False, True, True, False]


def test_a_run_too_short_to_learn_the_rescue_does_not_judge_the_end_of_training(tmp_path):
    config = load_config(
        preset="tiny",
        overrides=[
            f"episodes={EPISODES}",
            "seeds=5",
            f"malfunctions=[{{agent='agent_3', type='immobile', episode={SPLIT}}}]",
            f"evaluation.min_after_episodes={EPISODES - SPLIT + 1}",
        ],
    )
    metrics = _frame({"vdn": VDN, "ca-vdn": CA_VDN})
    result = analysis.analyse(metrics, config)
    judged = {v.claim: v for v in result.verdicts}
    end = [v for v in result.verdicts if v.at_end]
    assert len(end) == 4  # recovers, beats, and each algorithm's 90% of the new optimum
    assert all(v.verdict == "not judged" and "200 episodes after" in v.evidence for v in end)
    rescue = next(c for c in judged if "rescues" in c)
    assert judged[rescue].verdict == "yes"
    # Long enough, the same claims are judged.
    long_enough = config.model_copy(
        update={"evaluation": config.evaluation.model_copy(update={"min_after_episodes": 200})}
    )
    assert all(v.judged for v in analysis.analyse(metrics, long_enough).verdicts)


def test_each_run_is_judged_against_the_exact_optimum_of_its_own_network():
    """A CA-VDN run that supports green from episode 251 trains on Fig. 1(c)'s objective: its
    exact optimum there is the rescue (weighted 38 = 6 + 4 + 4 + 4 x 6, team 20)."""
    from coadapt.relations import RelationalNetwork

    config = load_config(
        preset="tiny",
        overrides=[
            f"episodes={EPISODES}",
            "seeds=5",
            f"malfunctions=[{{agent='agent_3', type='immobile', episode={SPLIT}}}]",
        ],
    )
    metrics = _frame({"vdn": VDN, "ca-vdn": CA_VDN})
    support = np.asarray(RelationalNetwork.support(4, ["agent_3"]).weights)
    ca = metrics["algorithm"] == "ca-vdn"
    late = ca & (metrics["episode"] > 250)
    metrics.loc[late, "relation_row"] = pd.Series(
        [support[int(a[-1])] for a in metrics.loc[late, "agent"]], index=metrics.index[late]
    )
    metrics.loc[ca & (metrics["episode"] == 250) & (metrics["agent"] == "agent_3"),
                "trigger_acted"] = True  # fmt: skip
    rows = analysis.objectives(metrics, config, tables.per_run_scores(metrics, SPLIT, 10))
    assert list(rows["seed"]) == [0, 1, 2, 3, 4] and set(rows["algorithm"]) == {"ca-vdn"}
    first = rows.iloc[0]
    assert first["from_episode"] == 251 and bool(first["final"])
    assert first["supported"] == ["green"] and first["coefficients"] == [1.0, 1.0, 1.0, 4.0]
    assert first["optimum_weighted"] == 38.0 and first["optimum_team"] == 20.0
    assert first["optimum_agents"] == [6.0, 4.0, 4.0, 6.0]
    assert first["score_weighted"] == 38.0 and first["score_team"] == 20.0
