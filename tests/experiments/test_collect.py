"""experiments/results/collect.py: finding job directories, reading each through RunRecord
(also files without a version), failed and killed jobs, bench reports."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from fake_runs import ARGO, bench_job, make_job

from experiments.results.aggregate import data_key
from experiments.results.collect import collect_runs
from mfp.record import RunRecord


def test_collect_runs_finds_every_job_and_its_status(logs):
    runs = collect_runs([logs])
    by_dir = {Path(r["dir"]).name: r for r in runs}
    assert len(runs) == 3 + 12 + 2  # checkpoints/ and .hydra/ are not job directories
    killed = by_dir["4_+experiment=ablation_ssam,seed=2"]
    assert killed["status"] == "failed" and "no metrics.json" in killed["reason"]
    assert killed["run_name"] == "ablation_ssam" and killed["seed"] == 2  # from .hydra/config.yaml
    assert data_key(killed) == ("synthetic", "argoverse", (6,))
    raised = by_dir["3_+experiment=ablation_ssam,seed=1"]
    assert raised["status"] == "failed" and raised["reason"] == (
        "metrics.json has no validation metrics (the job raised before evaluating); it raised "
        "RuntimeError: raised during fit")  # the record's error
    assert Path(raised["log"]).name == "train.log"
    ok = by_dir["0_seed=1"]
    assert ok["status"] == "ok" and ok["epochs"] == 8 and ok["train_scenes"] == 6000
    assert ok["max_epochs"] == 8 and ok["parameters"] == 473827 and ok["wall_time_s"] == 121.0
    assert ok["val"]["val/minADE_6"] == pytest.approx(1.0)
    assert ok["test"]["test/minADE_6"] == pytest.approx(1.05)
    assert ok["overrides"] == ["seed=1"] and ok["tags"] == ["default"]
    assert ok["data"]["timing"] == {"dt": 0.1, "t_hist": 20, "t_fut": 30}


def test_a_single_run_directory_and_a_metrics_file_are_accepted(logs):
    run = logs / "train/runs/2026-01-01_12-00-00_baseline_cv"
    assert [r["run_name"] for r in collect_runs(run)] == ["baseline_cv"]
    assert len(collect_runs([run / "metrics.json"])) == 1
    # the same job named twice (and through a folder above it) is read once
    assert len(collect_runs([run, run / "metrics.json", logs / "train/runs"])) == 2


def test_a_missing_directory_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="typo does not exist"):
        collect_runs([tmp_path / "logs/typo"])


def test_a_file_without_a_version_reads_like_the_current_record(tmp_path):
    """metrics.json as run.py wrote it before the schema had a version (no `version`, no
    `status`) gives the same job as the RunRecord-written one."""
    make_job(tmp_path, "new", "ablation_tsam", 2, 1.5)
    old = make_job(tmp_path, "old", "ablation_tsam", 2, 1.5)
    payload = json.loads((old / "metrics.json").read_text())
    for key in ("version", "status"):
        payload.pop(key)
    (old / "metrics.json").write_text(json.dumps(payload))
    a, b = collect_runs(tmp_path)
    assert a["dir"].endswith("new") and b["dir"].endswith("old")
    same = ("status", "run_name", "seed", "tags", "data", "val", "test", "parameters", "epochs",
            "git_revision", "wall_time_s", "max_epochs", "train_scenes")
    assert {k: a[k] for k in same} == {k: b[k] for k in same}
    assert a["status"] == "ok" and a["val"]["val/minFDE_6"] == pytest.approx(2.1 * 1.5)


def test_the_config_fills_what_the_record_leaves_out(tmp_path):
    d = make_job(tmp_path, "job", "ablation_trend", 4, 1.0)
    payload = json.loads((d / "metrics.json").read_text())
    for key in ("seed", "tags", "data", "task"):
        payload.pop(key)
    (d / "metrics.json").write_text(json.dumps(payload))
    (job,) = collect_runs(tmp_path)
    assert job["task"] == "train" and job["seed"] == 4 and job["tags"] == ["default"]
    assert job["data"] == {"source": "synthetic", "convention": "argoverse", "ks": [6],
                           "timing": None}  # the source's name from its _target_


def test_an_enum_task_and_the_av1_real_subset(tmp_path):
    d = make_job(tmp_path, "job", "mfp", 1, 1.0, data={**ARGO, "source": "argoverse"})
    payload = json.loads((d / "metrics.json").read_text())
    payload["task"] = "Task.eval"
    (d / "metrics.json").write_text(json.dumps(payload))
    cfg = yaml.safe_load((d / ".hydra/config.yaml").read_text())
    cfg["data"]["source"]["split_file"] = "av1_real"
    (d / ".hydra/config.yaml").write_text(yaml.safe_dump(cfg))
    (job,) = collect_runs(tmp_path)
    assert job["task"] == "eval" and job["data"]["source"] == "av1_real"


@pytest.mark.parametrize("text, reason", [
    ('{"task": "tra', "metrics.json is not valid JSON"),
    ("[1, 2]", "metrics.json: a run record is a JSON object, not list"),
])
def test_an_unreadable_record_is_a_failed_job_that_says_why(tmp_path, text, reason):
    d = make_job(tmp_path, "job", "ablation_tsam", 1, 1.0)
    (d / "metrics.json").write_text(text)
    (job,) = collect_runs(tmp_path)
    assert job["status"] == "failed" and job["reason"].startswith(reason)
    assert str(d) not in job["reason"]  # the table prints the job's directory beside it
    assert job["run_name"] == "ablation_tsam" and job["seed"] == 1  # from .hydra/config.yaml


def test_bench_report_is_found_through_the_record(tmp_path):
    """The record's `report` names the bench file; without a metrics.json (older runs) it is
    bench.json beside the config; the timed checkpoint falls back to the config's ckpt_path."""
    ckpt = tmp_path / "train" / "checkpoints" / "best.ckpt"
    named = bench_job(tmp_path, "named", ckpt, {"1": 3.0}, report="latency.json")
    older = bench_job(tmp_path, "older", None, {"1": 5.0}, report=None)
    cfg = yaml.safe_load((older / ".hydra/config.yaml").read_text())
    (older / ".hydra/config.yaml").write_text(yaml.safe_dump({**cfg, "ckpt_path": str(ckpt)}))
    missing = bench_job(tmp_path, "missing", ckpt, {"1": 1.0})
    (missing / "bench.json").unlink()
    RunRecord(task="bench", status="failed", error="ValueError: bench.threads=0\nmore\n").write(
        missing / "metrics.json")
    jobs = {Path(r["dir"]).name: r for r in collect_runs(tmp_path)}
    assert jobs["named"]["status"] == "ok" and jobs["named"]["bench"]["checkpoint"] == str(ckpt)
    assert jobs["named"]["bench"]["latency_ms"] == {"model[eager]": {"1": 3.0}}
    assert jobs["older"]["bench"]["latency_ms"] == {"model[eager]": {"1": 5.0}}
    assert jobs["older"]["bench"]["checkpoint"] == str(ckpt)
    assert jobs["missing"]["status"] == "failed" and jobs["missing"]["reason"] == (
        "no bench.json (the benchmark raised or is still running); it raised "
        "ValueError: bench.threads=0")  # the first line of the record's error
    record = RunRecord.read(named / "metrics.json")
    assert record.task == "bench" and record.report.endswith("latency.json")
