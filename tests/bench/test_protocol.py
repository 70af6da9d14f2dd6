"""mfp/bench/protocol.py on tiny settings: a well-formed bench.json, failures reported, never
hidden (no timing assertions: those are the bench's output, not its tests)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mfp.bench import run_bench
from mfp.bench.report import format_table
from mfp.model import ConstantVelocity


def test_bench_writes_well_formed_json(small_net, bench_cfg, scenes, tmp_path) -> None:
    net = small_net()
    others = {"dense": small_net(temporal_attention="dense", spatial_attention="dense"),
              "cv": ConstantVelocity(t_f=30, num_modes=6)}
    cfg = bench_cfg("bf16=true", "train=true", "train_batch=4", "train_iters=2", "train_dt=0.1",
                    "sweep_agents=[3,70]", "sweep_iters=2")
    callers_threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        report = run_bench(net, scenes, cfg, tmp_path, others=others, meta={"experiment": "tiny"})
        assert torch.get_num_threads() == 2  # the caller's count is back after the bench's 1
    finally:
        torch.set_num_threads(callers_threads)
    on_disk = json.loads((tmp_path / "bench.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    assert on_disk["experiment"] == "tiny" and on_disk["config"] == cfg
    assert on_disk["parameters"]["model"] == sum(p.numel() for p in net.parameters())
    assert on_disk["parameters"]["cv"] == 0
    assert on_disk["threads"] == 1 and on_disk["torch"] == torch.__version__
    assert on_disk["cpu"]["fp32_peak_gflops"] > 0 and on_disk["cpu"]["model"]
    assert set(on_disk["batches"]) == {"1", "4"}
    eager = {"model[eager]", "model[eager-bf16]", "dense[eager]", "cv[eager]"}
    for bs, entry in on_disk["batches"].items():
        assert entry["shape"] == [int(bs), 5]  # cut to 5 agents: no padding
        assert set(entry["timings"]) == eager
        for stats in entry["timings"].values():
            assert stats["iters"] == 3
            assert 0 < stats["min_ms"] <= stats["median_ms"] <= stats["p90_ms"]
            # scenes/s comes from the unrounded median; median_ms is rounded to 1 us
            assert stats["scenes_per_s"] == pytest.approx(
                int(bs) * 1e3 / stats["median_ms"], rel=1e-2 + 5e-4 / stats["median_ms"])
        assert entry["forward_gflops"]["model"] > 0 and entry["forward_gflops"]["cv"] == 0
        assert entry["ratio_to_model_eager"]["model[eager]"] == 1.0
        ops = entry["operator_calls"]
        assert set(ops) == eager and ops["model[eager]"]["top_level"] > 0
        # autocast casts inside the operators it wraps (and keeps the composed score map);
        # the count tells the attention modes apart, and the baseline's few ops from both
        assert ops["model[eager-bf16]"]["nested"] > ops["model[eager]"]["nested"]
        assert ops["dense[eager]"]["top_level"] != ops["model[eager]"]["top_level"]
        assert ops["cv[eager]"]["top_level"] < min(ops["dense[eager]"]["top_level"],
                                                   ops["model[eager]"]["top_level"])
    assert on_disk["batches"]["4"]["forward_gflops"]["model"] > \
        on_disk["batches"]["1"]["forward_gflops"]["model"]
    assert {"fp32", "bf16"} <= set(on_disk["bf16"]) and on_disk["bf16"]["scenes"] > 0
    assert np.isfinite(on_disk["bf16"]["bf16"]["minFDE_6"])
    assert on_disk["train"]["model"]["median_ms"] > 0
    sweep = on_disk["sweep"]
    assert [r["agents"] for r in sweep["rows"]] == [3, 70]
    assert all(set(r["timings"]) == {"model[eager]"} and r["peak_rss_mb"] > 0
               for r in sweep["rows"])
    assert set(sweep["fit"]) == {"model[eager]"} and np.isfinite(sweep["fit"]["model[eager]"]["exponent"])
    assert (tmp_path / "sweep.png").stat().st_size > 0


def test_table_shows_each_eager_runners_operator_count(small_net, bench_cfg, scenes,
                                                       tmp_path) -> None:
    report = run_bench(small_net(), scenes, bench_cfg("batch_sizes=[2]"), tmp_path,
                       others={"dense": small_net(temporal_attention="dense")})
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")
            for line in format_table(report).splitlines() if line.startswith("| ")}
    header = rows["model [backend]"]
    ops = header.index("ops")
    for name in ("model[eager]", "dense[eager]"):
        want = report["batches"]["2"]["operator_calls"][name]["top_level"]
        assert rows[name][ops] == str(want)


def test_failing_backend_is_reported_and_eager_still_runs(small_net, bench_cfg, scenes,
                                                          tmp_path) -> None:
    cfg = bench_cfg("batch_sizes=[1]", "backend=onnxruntime",
                    f"onnx_path={tmp_path / 'missing.onnx'}")
    report = run_bench(small_net(), scenes, cfg, tmp_path)
    assert "error" in report["backend"]
    assert set(report["batches"]["1"]["timings"]) == {"model[eager]"}
    assert "FAILED" in format_table(report)


def test_compile_that_fails_on_first_call_is_reported_once(small_net, bench_cfg, scenes,
                                                           tmp_path, monkeypatch) -> None:
    """A graph that cannot compile is dropped at the first batch size; the later batch sizes
    time eager without looking it up again."""
    def broken(*args, **kwargs):
        def call(batch):
            raise RuntimeError("inductor cannot build this graph")
        return call

    monkeypatch.setattr(torch, "compile", broken)
    report = run_bench(small_net(), scenes, bench_cfg("backend=compile"), tmp_path)
    assert "inductor cannot build" in report["backend"]["error"]
    for entry in report["batches"].values():
        assert "compile_s" not in entry
        assert set(entry["timings"]) == {"model[eager]"}


def test_a_config_that_is_not_the_composed_group_is_refused(small_net, bench_cfg, scenes,
                                                            tmp_path) -> None:
    cfg = bench_cfg()
    del cfg["iters"]
    with pytest.raises(ValueError, match=r"\['iters'\].*compose_config"):
        run_bench(small_net(), scenes, cfg, tmp_path)
    with pytest.raises(ValueError, match="train_dt"):
        run_bench(small_net(), scenes, bench_cfg("train=true", "train_dt=null"), tmp_path)


@pytest.mark.slow
def test_compile_backend_runs_every_batch_size(small_net, bench_cfg, scenes, tmp_path) -> None:
    """dynamic=False: each batch size compiles once (compile_s) and then times; minutes."""
    report = run_bench(small_net(), scenes, bench_cfg("backend=compile", "batch_sizes=[1,4,6]"),
                       tmp_path)
    assert "error" not in report["backend"], report["backend"]
    assert report["backend"]["inductor_options"] == {"cpp_wrapper": True}
    for entry in report["batches"].values():
        assert entry["compile_s"] >= 0
        assert set(entry["timings"]) == {"model[compile]", "model[eager]"}


@pytest.mark.slow
def test_compile_backend_with_bf16_times_a_compiled_autocast_graph(small_net, bench_cfg, scenes,
                                                                   tmp_path) -> None:
    report = run_bench(small_net(), scenes,
                       bench_cfg("backend=compile", "bf16=true", "batch_sizes=[2]"), tmp_path)
    entry = report["batches"]["2"]
    assert entry["compile_bf16_s"] >= 0, report["backend"]
    assert set(entry["timings"]) == {"model[compile]", "model[compile-bf16]", "model[eager]",
                                     "model[eager-bf16]"}


def test_power_law_recovers_an_exact_one():
    from mfp.bench.protocol import power_law

    agents = [10, 25, 100, 300]
    fit = power_law(agents, [0.5 * n ** 1.3 for n in agents])
    assert fit == {"exponent": pytest.approx(1.3, abs=1e-3), "scale_ms": pytest.approx(0.5, rel=1e-3)}


def test_agent_sweep_times_every_runner_side_by_side(small_net, scenes, tmp_path) -> None:
    from mfp.bench.protocol import agent_sweep

    nets = {"model[eager]": small_net(), "model[other]": small_net(temporal_attention="dense")}
    sweep = agent_sweep(nets, scenes, [4, 12], iters=2, warmup=1, rounds=2, out_dir=tmp_path)
    assert [r["agents"] for r in sweep["rows"]] == [4, 12]
    assert all(set(r["timings"]) == set(nets) for r in sweep["rows"])
    assert set(sweep["fit"]) == set(nets)
    assert "model[other] (batch 1, median ms)" in format_table(
        {"cpu": {"model": "x", "fp32_peak_gflops": 1, "peak_assumption": "-"}, "threads": 1,
         "torch": "-", "load_avg_start": [0], "load_avg_end": [0], "backend": {"name": "eager"},
         "batches": {}, "parameters": {}, "peak_rss_mb": 1, "sweep": sweep})
    one = agent_sweep({"m": small_net()}, scenes, [4], iters=1, warmup=0, rounds=1,
                      out_dir=tmp_path)
    assert one["fit"] == {}  # one count fits no law
