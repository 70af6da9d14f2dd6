"""experiments/results/names.py: the label names agree with mfp's, and blocks say in words what
they were measured on and whether the paper's numbers compare."""

from __future__ import annotations

from experiments.results.names import (
    AGENT_TYPES,
    MANEUVERS,
    comparability,
    data_label,
    paper_dataset,
    short_label,
)


def test_label_names_agree_with_the_package():
    from mfp.data.batch import AGENT_TYPES as TYPES
    from mfp.data.batch import MANEUVERS as MANOEUVRES

    assert MANEUVERS == MANOEUVRES and AGENT_TYPES == TYPES


def test_a_block_states_its_data_timing_and_k():
    key = ("synthetic", "argoverse", (6,))
    assert data_label(key, {"dt": 0.1, "t_hist": 20, "t_fut": 30}) == (
        "synthetic scenes (mfp's generator), Argoverse 1 timing and metric convention "
        "(10 Hz, 20 observed + 30 future steps; K = 6)")
    assert short_label(("nuscenes", "nuscenes", (5, 10))) == \
        "nuScenes (real), nuScenes convention, K = 5, 10"


def test_comparability_with_the_paper():
    assert comparability(("synthetic", "argoverse", (6,)), "val").startswith("NOT comparable")
    assert comparability(("argoverse", "argoverse", (6,)), "test").startswith(
        "Same data set as the paper (real Argoverse 1, our test split")
    assert "not comparable" in comparability(("av1_real", "argoverse", (6,)), "val")
    assert paper_dataset(("ethucy_eth", "nuscenes", (20,))) is None  # no data set of the paper
    assert comparability(("ethucy_eth", "nuscenes", (20,)), "val") == \
        "The paper reports no numbers for this data."


def test_the_headline_takes_the_settings_recipe_and_the_ablations_take_mfp():
    from experiments.results.names import full_and_baselines, full_model_name, headline_model_name
    # av1_real with both the tuned recipe and the quick-budget sweep of Tables 4 and 5
    rows = {"av1_real": ["recipe run"], "mfp": ["quick run"], "ablation_tsam": ["quick run"],
            "baseline_cv": ["cv run"]}
    assert headline_model_name(rows) == "av1_real"
    assert full_model_name(rows) == "mfp"  # beside ablations of the same budget
    assert full_and_baselines(rows) == ["av1_real", "baseline_cv"]
    # the synthetic default has only `mfp`, which is both
    assert headline_model_name({"mfp": ["run"]}) == full_model_name({"mfp": ["run"]}) == "mfp"
    assert headline_model_name({"baseline_cv": ["run"]}) is None
