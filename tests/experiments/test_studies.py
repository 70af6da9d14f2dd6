"""experiments/results/studies.py: breakdowns by group, ETH/UCY beside the published numbers,
robustness to corrupted histories (kept out of the paper's tables)."""

from __future__ import annotations

import pytest
from fake_runs import corruption_logs, edit_job, eth_logs, make_job, row_of

from experiments.results.collect import collect_runs
from experiments.results.paper_tables import build_tables


def test_breakdowns_list_manoeuvres_and_agent_types(paper, tmp_path):
    d = make_job(tmp_path, "0", "mfp", 1, 1.0)
    edit_job(d, metrics_update={"val": {"val/minFDE_6/pedestrian": 0.7, "val/minADE_6/pedestrian": 0.3,
                                        "val/MR_6/pedestrian": 0.05}})
    out = build_tables(collect_runs(tmp_path), paper)["breakdowns"]
    assert "| left_turn (manoeuvre) | 1.100 | 2.310 | 0.110 |" in out
    assert "| pedestrian (agent type) | 0.300 | 0.700 | 0.050 |" in out
    assert "straight" not in out  # a group nobody logged is not a row


def test_ethucy_table_sets_each_fold_beside_the_published_numbers(paper, tmp_path):
    tabs = build_tables(collect_runs(eth_logs(tmp_path)), paper)
    eth = tabs["ethucy"]
    assert "| Social-GAN | 0.81 / 1.52 | 0.72 / 1.61 |" in eth
    assert "AgentFormer" in eth and "Trajectron++" in eth
    # ours: test-split minADE_20 = 1.05 * base * 6 / 20 with base 0.1 (ETH) ... 0.5 (ZARA2):
    # ETH 0.0315 / FDE 0.066; the mean over the five folds 0.0945 / 0.198
    ours = row_of(eth, "mfp (ours) (`ethucy`)")
    assert ours[1] == "0.03 / 0.07" and ours[6] == "0.09 / 0.20"
    assert ours[7] == "this repository, 1 run(s) per fold"
    # Social-GAN's per-window aggregation beside it (1.1 times the per-pedestrian values here)
    window = row_of(eth, "mfp (ours) (`ethucy`), per window")
    assert window[1] == "0.03 / 0.07" and window[6] == "0.10 / 0.22"
    assert row_of(eth, "constant velocity (ours) (`baseline_cv`), per window")[6] == "0.17 / 0.36"
    assert "ethucy" not in tabs["table1"]  # no fold is a nuScenes row of Table 1
    assert "other" not in tabs


def test_runs_without_the_window_metric_show_a_dash(paper, tmp_path):
    eth = build_tables(collect_runs(eth_logs(tmp_path, window=False)), paper)["ethucy"]
    assert row_of(eth, "mfp (ours) (`ethucy`)")[6] == "0.09 / 0.20"
    assert row_of(eth, "mfp (ours) (`ethucy`), per window")[1:7] == ["—"] * 6


def test_ethucy_average_needs_every_fold(paper, tmp_path):
    eth = build_tables(collect_runs(eth_logs(tmp_path, ("eth", "hotel"))), paper)["ethucy"]
    ours = row_of(eth, "mfp (ours) (`ethucy`)")
    assert ours[3] == "—" and ours[6] == "—"  # UNIV not run; AVG of 2 of 5 folds not printed


def test_corruption_study_table_and_isolation(paper, tmp_path):
    tabs = build_tables(collect_runs(corruption_logs(tmp_path / "logs")), paper)
    corr = tabs["corruption"]
    lines = [row_of(corr, f"| {rate} | 0 |") for rate in ("0", "0.1", "0.3")]
    # clean: minFDE = 2.1 * (1.01, 1.02) for both rows: mean 2.1315, sample std 0.015
    for mean_std in (lines[0][2], lines[0][4]):
        mean, std = mean_std.split(" ± ")
        assert float(mean) == pytest.approx(2.1315, abs=1e-3) and std == "0.015"
    assert lines[0][3] == lines[0][5] == "+0.0 %"
    assert lines[1][3] == "+5.0 %" and lines[1][5] == "+20.0 %"  # mfp grows 0.5 x rate, ablation 2 x
    assert lines[2][3] == "+15.0 %" and lines[2][5] == "+60.0 %"
    # the corrupted evaluations never enter Table 4: its full-model row is the clean training runs
    full = row_of(tabs["table4"], "(`mfp`)")
    assert full[7] == "1.000 ± 0.000" and full[-1] == "1,2"  # the clean evals would give 1.015
