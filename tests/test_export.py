"""`mfp.export`: ONNX, TorchScript and torch.export files match eager on padded real-scene
batches, and the bench's onnxruntime backend predicts what eager predicts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from mfp.bench import run_bench
from mfp.bench.scenes import make_batch
from mfp.build import compose_config
from mfp.data.batch import collate_scenes
from mfp.data.sources.synthetic import SyntheticSource
from mfp.export import (
    ExportParityError,
    ModuleRunner,
    OnnxRunner,
    max_abs_diff,
    onnx_available,
    parity_batches,
    run_export,
)
from mfp.model import MFPNet

SMALL = dict(hidden=16, heads=2, gate_hidden=8, ffn_mult=2, dropout=0.0)
NO_ONNX = onnx_available()


def _trained(net: MFPNet) -> MFPNet:
    """Random gate outputs (zero at init would hide a wrong gate in the export)."""
    for module in net.modules():
        if hasattr(module, "gate_out"):
            torch.nn.init.normal_(module.gate_out.weight)
    return net.eval()


@pytest.fixture(scope="module")
def scenes():
    return SyntheticSource(num_scenes={"val": 40}).load_unit("val", 0)


def composed(group: str, *overrides: str) -> dict:
    """The `export` or `bench` block as Hydra composes it, as the tasks pass it on."""
    cfg = compose_config([f"{group}.{o}" for o in overrides])
    return OmegaConf.to_container(cfg[group], resolve=True)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return _trained(MFPNet(**SMALL))


@pytest.fixture(scope="module")
def exported(net, scenes, tmp_path_factory):
    """Every format, exported once for the module: (report, directory)."""
    out = tmp_path_factory.mktemp("export")
    return run_export(net, scenes, composed("export"), out), out


def test_parity_batches_are_padded(scenes) -> None:
    for batch in parity_batches(scenes):
        assert not bool(batch.agent_mask.all())  # padding agents present
        assert not bool(batch.hist_mask[batch.agent_mask].all())  # and unobserved steps


def test_every_format_matches_eager(net, scenes, exported) -> None:
    report, tmp_path = exported
    assert json.loads((tmp_path / "export.json").read_text()) == json.loads(json.dumps(report))
    formats = ["torchscript", "export"]
    if NO_ONNX is None:
        formats.append("onnx")
    else:  # without the extra, ONNX is reported as skipped with the reason
        assert "pip install" in report["files"]["onnx"]["skipped"]
    for fmt in formats:
        entry = report["files"][fmt]
        assert entry["ok"] and entry["max_abs_diff"] <= 1e-4
    # dynamic axes: a batch and agent count unlike the traced example
    batch = collate_scenes(scenes[10:17])
    with torch.inference_mode():
        want = net(batch)
    runners = [ModuleRunner(torch.jit.load(str(tmp_path / "model.ts"))),
               ModuleRunner(torch.export.load(str(tmp_path / "model.pt2")).module())]
    if NO_ONNX is None:
        runners.append(OnnxRunner(tmp_path / "model.onnx", threads=1))
    for runner in runners:
        assert max(max_abs_diff(runner(batch), want).values()) <= 1e-4


def test_parity_failure_raises(net, scenes, tmp_path) -> None:
    with pytest.raises(ExportParityError, match="torchscript"):
        run_export(net, scenes, composed("export", "formats=[torchscript]", "atol=-1.0"),
                   tmp_path)
    assert json.loads((tmp_path / "export.json").read_text())["files"]["torchscript"]["ok"] is False


@pytest.mark.skipif(NO_ONNX is not None, reason=str(NO_ONNX))
def test_onnxruntime_backend_equals_eager(net, scenes, exported, tmp_path) -> None:
    path = exported[1] / "model.onnx"
    cfg = composed("bench", "backend=onnxruntime", f"onnx_path={path}", "warmup=1", "iters=2",
                   "batch_sizes=[3]", "agents=4", "threads=1")
    report = run_bench(net, scenes, cfg, tmp_path)
    assert "error" not in report["backend"]
    assert set(report["batches"]["3"]["timings"]) == {"model[onnxruntime]", "model[eager]"}
    batch = make_batch(scenes, 6)
    with torch.inference_mode():
        want = net(batch)
    runner = OnnxRunner(path, threads=1)
    assert runner.settings["graph_optimization_level"] == "ORT_ENABLE_ALL"
    assert runner.settings["execution_mode"] == "ORT_SEQUENTIAL"
    assert report["backend"]["session"]["intra_op_num_threads"] == 1
    got = runner(batch)
    assert max(max_abs_diff(got, want).values()) <= 1e-4
    torch.testing.assert_close(got["traj"], want["traj"], atol=1e-4, rtol=0)


def test_export_task_names_its_report_in_the_run_record(tmp_path) -> None:
    """task=export through the real configs and mfp.run: metrics.json points at export.json."""
    from mfp.run import run

    run(compose_config(["task=export", "export.formats=[torchscript]", "print_config=false",
                        "data.source.num_scenes.val=16", "data.preprocess_workers=0",
                        "bench.scenes.num_scenes=16", "model.net.hidden=16", "model.net.heads=2",
                        f"paths.cache_dir={tmp_path / 'cache'}", f"paths.output_dir={tmp_path}"]))
    record = json.loads((tmp_path / "metrics.json").read_text())
    assert record["task"] == "export" and record["status"] == "ok"
    report = json.loads(Path(record["report"]).read_text())
    assert report["files"]["torchscript"]["ok"] and (tmp_path / "model.ts").exists()
