"""`mfp.bench` on tiny settings: a well-formed bench.json (no timing assertions)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mfp.bench import (
    DEFAULTS,
    compile_options,
    cpu_info,
    grown_scene,
    load_scenes,
    main,
    nearest_agents,
    run_bench,
    scenes_with_agents,
)
from mfp.model import ConstantVelocity, MFPNet

SMALL = dict(hidden=16, heads=2, gate_hidden=8, ffn_mult=2, dropout=0.0)
TINY = {"warmup": 1, "iters": 3, "batch_sizes": [1, 4], "agents": 5, "threads": 1}


@pytest.fixture(scope="module")
def scenes():
    return load_scenes("synthetic", 48)


def test_bench_writes_well_formed_json(scenes, tmp_path) -> None:
    torch.manual_seed(0)
    net = MFPNet(**SMALL)
    others = {"dense": MFPNet(**SMALL, temporal_attention="dense", spatial_attention="dense"),
              "cv": ConstantVelocity(t_f=30, num_modes=6)}
    cfg = {**TINY, "bf16": True, "train": True, "train_batch": 4, "train_iters": 2,
           "sweep_agents": [3, 70], "sweep_iters": 2}
    report = run_bench(net, scenes, cfg, tmp_path, others=others)
    on_disk = json.loads((tmp_path / "bench.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    assert on_disk["parameters"]["model"] == sum(p.numel() for p in net.parameters())
    assert on_disk["parameters"]["cv"] == 0
    assert on_disk["threads"] == 1 and on_disk["torch"] == torch.__version__
    assert on_disk["cpu"]["fp32_peak_gflops"] > 0 and on_disk["cpu"]["model"]
    assert set(on_disk["batches"]) == {"1", "4"}
    for bs, entry in on_disk["batches"].items():
        assert entry["shape"] == [int(bs), 5]  # cut to 5 agents: no padding
        assert set(entry["timings"]) == {"model[eager]", "model[eager-bf16]", "dense[eager]",
                                         "cv[eager]"}
        for stats in entry["timings"].values():
            assert stats["iters"] == 3
            assert 0 < stats["min_ms"] <= stats["median_ms"] <= stats["p90_ms"]
            assert stats["scenes_per_s"] == pytest.approx(int(bs) * 1e3 / stats["median_ms"],
                                                          rel=1e-2)
        assert entry["forward_gflops"]["model"] > 0 and entry["forward_gflops"]["cv"] == 0
        assert entry["ratio_to_model_eager"]["model[eager]"] == 1.0
    assert on_disk["batches"]["4"]["forward_gflops"]["model"] > \
        on_disk["batches"]["1"]["forward_gflops"]["model"]
    assert {"fp32", "bf16"} <= set(on_disk["bf16"]) and on_disk["bf16"]["scenes"] > 0
    assert np.isfinite(on_disk["bf16"]["bf16"]["minFDE_6"])
    assert on_disk["train"]["model"]["median_ms"] > 0
    assert [r["agents"] for r in on_disk["sweep"]["rows"]] == [3, 70]
    assert (tmp_path / "sweep.png").stat().st_size > 0


def test_failing_backend_is_reported_and_eager_still_runs(scenes, tmp_path) -> None:
    report = run_bench(MFPNet(**SMALL), scenes, {**TINY, "batch_sizes": [1],
                                                 "backend": "onnxruntime",
                                                 "onnx_path": str(tmp_path / "missing.onnx")},
                       tmp_path)
    assert "error" in report["backend"]
    assert set(report["batches"]["1"]["timings"]) == {"model[eager]"}


def test_scene_cutting_and_growing_keep_the_target(scenes) -> None:
    big = max(scenes, key=lambda s: s.num_agents)
    cut = nearest_agents(big, 4)
    assert cut.num_agents == 4
    np.testing.assert_array_equal(cut.hist[0], big.hist[0])
    dist = np.linalg.norm(big.hist[1:, -1, :2], axis=-1)
    dist = np.where(big.hist_mask[1:, -1], dist, np.inf)
    kept = np.linalg.norm(cut.hist[1:, -1, :2], axis=-1)
    assert kept.max() <= np.sort(dist)[2] + 1e-6
    grown = grown_scene(scenes, 150)
    assert grown.num_agents == 150 and grown.validate()
    np.testing.assert_array_equal(grown.hist[0], scenes[0].hist[0])
    with pytest.raises(ValueError, match="bench.agents"):
        scenes_with_agents(scenes, 10_000)


def test_cpu_peak_is_cores_times_lanes_times_clock() -> None:
    info = cpu_info()
    expect = (info["physical_cores"] * info["fma_units_per_core"] * info["fp32_lanes"] * 2
              * info["mhz"] / 1e3)
    assert info["fp32_peak_gflops"] == pytest.approx(expect, abs=0.1)
    assert str(info["fp32_lanes"]) in info["peak_assumption"]


def test_cli_runs_a_variant(tmp_path) -> None:
    report = main(["--net", "hidden=16", "heads=2", "gate_hidden=8", "ffn_mult=2",
                   "--experiment", "dense", "--compare", "sparse", "--num-scenes", "24",
                   "--iters", "2", "--warmup", "1", "--batch-sizes", "2", "--agents", "3",
                   "--threads", "1", "--out", str(tmp_path)])
    assert set(report["batches"]["2"]["timings"]) == {"model[eager]", "sparse[eager]"}
    assert (tmp_path / "bench.json").exists()


def test_compile_options_map_the_config_keys() -> None:
    assert DEFAULTS["compile_freezing"] is False and DEFAULTS["compile_cpp_wrapper"] is True
    assert compile_options(DEFAULTS) == {"cpp_wrapper": True}
    assert compile_options({"compile_freezing": False}) == {}
    both = compile_options({"compile_mode": "max-autotune-no-cudagraphs",
                            "compile_freezing": True, "compile_cpp_wrapper": True})
    assert both["max_autotune"] is True and both["freezing"] is True and both["cpp_wrapper"]


@pytest.mark.slow
def test_compile_backend_runs_every_batch_size(scenes, tmp_path) -> None:
    """dynamic=False: each batch size compiles once (compile_s) and then times; minutes."""
    torch.manual_seed(0)
    report = run_bench(MFPNet(**SMALL), scenes, {**TINY, "backend": "compile",
                                                 "batch_sizes": [1, 4, 6]}, tmp_path)
    assert "error" not in report["backend"], report["backend"]
    assert report["backend"]["inductor_options"] == {"cpp_wrapper": True}
    for entry in report["batches"].values():
        assert entry["compile_s"] >= 0
        assert set(entry["timings"]) == {"model[compile]", "model[eager]"}


@pytest.mark.slow
def test_compile_backend_with_bf16_times_a_compiled_autocast_graph(scenes, tmp_path) -> None:
    report = run_bench(MFPNet(**SMALL), scenes, {**TINY, "backend": "compile", "bf16": True,
                                                 "batch_sizes": [2]}, tmp_path)
    entry = report["batches"]["2"]
    assert entry["compile_bf16_s"] >= 0, report["backend"]
    assert set(entry["timings"]) == {"model[compile]", "model[compile-bf16]", "model[eager]",
                                     "model[eager-bf16]"}


def test_flops_are_counted_also_where_linears_run_fused(scenes, monkeypatch) -> None:
    """FlopCounterMode sees aten matmuls only; the fused oneDNN Linear must not hide them."""
    from mfp.bench import forward_flops, make_batch
    from mfp.model import fused

    net = MFPNet(**SMALL).eval()
    batch = make_batch(scenes_with_agents(scenes, 5), 4)
    plain = forward_flops(net, batch)
    monkeypatch.setattr(fused, "FUSED_MIN_ROWS", 1)  # every Linear takes the fused path
    assert forward_flops(net, batch) == plain > 0
    assert fused._enabled  # the counter restores the switch


def test_compile_that_fails_on_first_call_is_reported_once(scenes, tmp_path, monkeypatch) -> None:
    """A graph that cannot compile is dropped at the first batch size; the later ones still
    time eager (they used to look the dropped runner up again and raise)."""
    def broken(*args, **kwargs):
        def call(batch):
            raise RuntimeError("inductor cannot build this graph")
        return call

    monkeypatch.setattr(torch, "compile", broken)
    report = run_bench(MFPNet(**SMALL), scenes, {**TINY, "backend": "compile"}, tmp_path)
    assert "inductor cannot build" in report["backend"]["error"]
    for entry in report["batches"].values():
        assert "compile_s" not in entry
        assert set(entry["timings"]) == {"model[eager]"}
