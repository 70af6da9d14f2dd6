"""mfp/tasks/bench.py end to end: `task=bench` through the real Hydra configs and mfp.run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mfp.build import build_datamodule, build_net, compose_config
from mfp.run import run

from .conftest import TINY


@pytest.fixture
def bench_run(tmp_path_factory):
    """`bench_run(*overrides)`: runs task=bench on tiny synthetic data and a tiny network;
    returns (bench.json, metrics.json) as dicts."""
    cache = tmp_path_factory.getbasetemp() / "bench-cache"  # shared: scenes generated once

    def launch(*overrides: str, out: Path | None = None) -> tuple[dict, dict]:
        out = out or tmp_path_factory.mktemp("bench-run")
        cfg = compose_config(["task=bench", *tiny_run(cache), f"paths.output_dir={out}",
                              *overrides])
        run(cfg)
        return (json.loads((out / "bench.json").read_text()),
                json.loads((out / "metrics.json").read_text()))
    return launch


def tiny_run(cache: Path) -> list[str]:
    return [*TINY, "bench.batch_sizes=[2]", "bench.scenes.num_scenes=24",
            "data.source.num_scenes.val=24", "data.preprocess_workers=0",
            "model.net.hidden=16", "model.net.heads=2", "model.net.temporal_layers=1",
            "print_config=false", f"paths.cache_dir={cache}"]


def test_compared_overlays_are_this_runs_network_with_their_changes(bench_run,
                                                                    tmp_path) -> None:
    bench, record = bench_run("bench.compare=[attention_dense,baseline_cv,peer_crat_pred]",
                              "+bench.variants={wide: {hidden: 32}}")
    assert set(bench["batches"]["2"]["timings"]) == {
        "model[eager]", "attention_dense[eager]", "baseline_cv[eager]", "peer_crat_pred[eager]",
        "wide[eager]"}
    # attention_dense on top of this run's tiny network: what Hydra composes for the overlay
    # with the same overrides (not the overlay's full-size defaults)
    dense_cfg = compose_config([*tiny_run(tmp_path), "+experiment=attention_dense"])
    want = build_net(dense_cfg, build_datamodule(dense_cfg))
    params = bench["parameters"]
    assert params["attention_dense"] == sum(p.numel() for p in want.parameters())
    assert params["attention_dense"] != params["model"]  # no selective gate
    assert params["baseline_cv"] == 0  # a network class of its own
    assert params["peer_crat_pred"] == 514_920  # the peer at its published size (515K)
    assert "peer_crat_pred[eager]" in bench["batches"]["2"]["ratio_to_model_eager"]
    assert params["wide"] > params["model"]
    assert not {"compare", "variants", "scenes"} & set(bench["config"])
    assert record["task"] == "bench" and record["status"] == "ok"
    assert record["report"].endswith("bench.json") and record["parameters"] == params["model"]


def test_training_step_uses_the_data_sets_time_step(bench_run) -> None:
    bench, _ = bench_run("+experiment=synthetic_nuscenes", "bench.train=true",
                         "bench.train_batch=2", "bench.train_iters=1", "bench.iters=1")
    assert bench["config"]["train_dt"] == 0.5  # 2 Hz, not the Argoverse default of 0.1 s
    assert bench["train"]["model"]["iters"] == 1


def test_an_unknown_split_is_refused_by_name(bench_run) -> None:
    with pytest.raises(ValueError, match="bench.scenes.split='predict'"):
        bench_run("bench.scenes.split=predict")
