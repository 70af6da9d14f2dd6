"""experiments/results/aggregate.py: mean ± sample std over seeds (values worked out by hand),
one run per seed, cells of failed and partial rows."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from fake_runs import cell, make_job

from experiments.results.aggregate import (
    aggregate,
    dedupe,
    fmt_agg,
    group_runs,
    kept_dirs,
    runs_cell,
)
from experiments.results.collect import collect_runs
from experiments.results.paper_tables import build_tables


def job(status="ok", seed=1, finished=0.0, d="x", **val) -> dict:
    return {"status": status, "seed": seed, "finished": finished, "dir": d, "log": f"{d}/train.log",
            "val": {f"val/{k}": v for k, v in val.items()}}


def test_aggregate_is_mean_and_sample_std_of_finished_finite_values():
    runs = [job(minFDE_6=v) for v in (1.0, 2.0, float("nan"))] + [job("failed", minFDE_6=100.0)]
    # mean of 1 and 2; sample std: sqrt(((1 - 1.5)^2 + (2 - 1.5)^2) / (2 - 1)) = sqrt(0.5)
    assert aggregate(runs, "val", "minFDE_6") == {"mean": 1.5, "std": pytest.approx(0.5 ** 0.5),
                                                  "n": 2}
    assert aggregate(runs[:1], "val", "minFDE_6") == {"mean": 1.0, "std": None, "n": 1}
    assert aggregate(runs, "val", "MR_6") == {"mean": None, "std": None, "n": 0}


def test_cells_show_std_and_how_many_runs_logged_a_metric():
    assert fmt_agg({"mean": 1.6667, "std": 0.2082, "n": 3}, 3, 3) == "1.667 ± 0.208"
    assert fmt_agg({"mean": 2.86, "std": None, "n": 1}, 2, 2) == "2.86 (n=1)"
    assert fmt_agg({"mean": None, "std": None, "n": 0}, 2, 3) == "—"


def test_runs_cell_names_the_first_failed_log():
    assert runs_cell([]) == "—"
    assert runs_cell([job(), job()]) == "2"
    assert runs_cell([job(), job("failed", d="a")]) == "1; 1 failed (see a/train.log)"
    assert runs_cell([job("failed", d="a"), job("failed", d="b")]) == \
        "failed (see a/train.log and 1 more)"


def test_one_run_per_seed_finished_over_failed_then_latest():
    runs = [job("failed", 1, 5.0, "a"), job("ok", 1, 1.0, "b"),       # finished beats failed
            job("ok", 2, 1.0, "c"), job("ok", 2, 3.0, "d"),           # the later one counts
            job("ok", None, 0.0, "e"), job("ok", None, 0.0, "f")]     # unseeded: all count
    assert [r["dir"] for r in dedupe(runs)] == ["b", "d", "e", "f"]


def test_rows_are_mean_and_sample_std_over_seeds(paper, logs):
    t4 = build_tables(collect_runs([logs]), paper, "val")["table4"]
    # ablation_tsam: bases 1.5, 1.6, 1.9 -> mean 1.667, sample std 0.208; minFDE = 2.1 x
    assert cell(t4, "`ablation_tsam`", "minADE_6 (ours)", "ID") == "1.667 ± 0.208"
    assert cell(t4, "`ablation_tsam`", "minFDE_6 (ours)", "ID") == "3.500 ± 0.437"
    assert cell(t4, "`ablation_tsam`", "Runs", "ID") == "3"
    assert cell(t4, "`ablation_tsam`", "Seeds", "ID") == "1,2,3"
    assert cell(t4, "full model", "minADE_6 (ours)", "ID") == "1.200 ± 0.200"
    # the paper's number for the same row sits beside ours
    assert cell(t4, "`ablation_tsam`", "minADE_5 (paper)", "ID") == "1.35"
    assert cell(t4, "`ablation_tsam`", "brierFDE_5 (paper)", "ID") == "3.50"


def test_test_stage_reads_test_metrics(paper, logs):
    t4 = build_tables(collect_runs([logs]), paper, "test")["table4"]
    # test metrics are 1.05 x the val ones: 1.575, 1.68, 1.995
    assert cell(t4, "`ablation_tsam`", "minADE_6 (ours)", "ID") == "1.750 ± 0.219"
    assert "test split" in t4


def test_finished_seeds_of_a_partly_failed_row_are_kept(paper, logs):
    t4 = build_tables(collect_runs([logs]), paper, "val")["table4"]
    runs = cell(t4, "`ablation_filter`", "Runs", "ID")
    assert runs.startswith("2; 1 failed (see ") and "ablation_filter,seed=3" in runs
    assert cell(t4, "`ablation_filter`", "minADE_6 (ours)", "ID") == "2.100 ± 0.141"
    assert cell(t4, "`ablation_filter`", "Seeds", "ID") == "1,2"


def test_a_rerun_of_a_failed_seed_replaces_it(paper, logs):
    rerun = logs / "train/multiruns/2026-01-02_09-00-00_mfp"
    rerun.mkdir(parents=True)
    make_job(rerun, "0_+experiment=ablation_filter,seed=3", "ablation_filter", 3, 2.4,
             tags=["table4", "ablation_filter"])
    runs = collect_runs([logs])
    t4 = build_tables(runs, paper, "val")["table4"]
    assert cell(t4, "`ablation_filter`", "Runs", "ID") == "3"
    assert cell(t4, "`ablation_filter`", "minADE_6 (ours)", "ID") == "2.200 ± 0.200"
    killed = next(r["dir"] for r in runs if r["dir"].endswith("8_+experiment=ablation_filter,seed=3"))
    assert killed not in kept_dirs(runs)


def test_a_rerun_of_a_finished_seed_counts_once_the_latest(tmp_path, paper):
    first = make_job(tmp_path / "a", "job", "ablation_tsam", 1, 1.0)
    second = make_job(tmp_path / "b", "job", "ablation_tsam", 1, 3.0)
    os.utime(first / "metrics.json", (2_000_000_000, 2_000_000_000))  # `a` finished last
    os.utime(second / "metrics.json", (1_000_000_000, 1_000_000_000))
    t4 = build_tables(collect_runs(tmp_path), paper, "val")["table4"]
    assert cell(t4, "`ablation_tsam`", "minADE_6 (ours)", "ID") == "1.000"
    assert cell(t4, "`ablation_tsam`", "Runs", "ID") == "1"


def test_blocks_split_by_data_and_leave_out_other_tasks(tmp_path):
    from fake_runs import NUSC, edit_job

    make_job(tmp_path, "argo", "mfp", 1, 1.0)
    make_job(tmp_path, "nusc", "mfp", 1, 1.0, data=NUSC)
    edit_job(make_job(tmp_path, "pred", "mfp", 2, 1.0), cfg_update={"task": "predict"},
             metrics_update={"task": "predict"})
    blocks = group_runs(collect_runs(tmp_path))
    assert list(blocks) == [("synthetic", "argoverse", (6,)), ("synthetic", "nuscenes", (5, 10))]
    assert all([Path(r["dir"]).name for r in rows["mfp"]] in (["argo"], ["nusc"])
               for rows in blocks.values())
