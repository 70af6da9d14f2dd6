"""`mfp.export`: ONNX, TorchScript, torch.export and AOTInductor files match eager on padded
real-scene batches, and the bench's onnxruntime and aoti backends predict what eager predicts."""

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
    AotiPackageError,
    AotiRunner,
    AotiUnavailableError,
    ExportParityError,
    ModuleRunner,
    OnnxRunner,
    aoti_available,
    aoti_options,
    calls_native_kernels,
    export_aoti,
    max_abs_diff,
    onnx_available,
    parity_batches,
    run_export,
    trace_program,
)
from mfp.model import MFPNet, native

SMALL = dict(hidden=16, heads=2, gate_hidden=8, ffn_mult=2, dropout=0.0)
# one layer per stack: an AOTInductor compile of it takes ~40 s of CPU here (most of it g++)
TINY = dict(SMALL, temporal_layers=1, social_layers=1, mode_layers=1)
NO_ONNX = onnx_available()
NO_AOTI = aoti_available()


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
    """Every format but AOTInductor (its own fixture, on a tinier net), exported once for the
    module: (report, directory)."""
    out = tmp_path_factory.mktemp("export")
    return run_export(net, scenes, composed("export", "formats=[onnx,torchscript,export]"),
                      out), out


@pytest.fixture(scope="module")
def tiny_net():
    torch.manual_seed(1)
    return _trained(MFPNet(**TINY))


@pytest.fixture(scope="module")
def aoti_exported(tiny_net, scenes, tmp_path_factory):
    """The AOTInductor package of `tiny_net`, through run_export: (report, package path)."""
    if NO_AOTI is not None:
        pytest.skip(NO_AOTI)
    out = tmp_path_factory.mktemp("aoti")
    report = run_export(tiny_net, scenes, composed("export", "formats=[aoti]"), out)
    return report, out / "model.aoti.pt2"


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


def test_aoti_package_matches_eager_on_unseen_batch_and_agent_counts(tiny_net, scenes,
                                                                     aoti_exported) -> None:
    report, path = aoti_exported
    entry = report["files"]["aoti"]
    assert entry["ok"] and entry["max_abs_diff"] <= 1e-4 and entry["path"] == str(path)
    assert entry["inductor_options"]["freezing"] is False  # conf/config.yaml export.aoti
    runner = AotiRunner(path)  # a fresh load: only the file, no network or config
    assert runner.threads == torch.get_num_threads()
    assert runner.signature["hist"] == {"dtype": "float32", "trailing": [20, 4]}
    # one scene, a few, and every scene padded to the largest (the byte-argmax regression:
    # padded agents once read indices out of range inside the compiled kernel)
    for batch in (collate_scenes(scenes[3:4]), collate_scenes(scenes[10:17]),
                  collate_scenes(scenes)):
        assert list(batch.hist.shape[:2]) != report["example_batch"]
        with torch.inference_mode():
            want = tiny_net(batch)
        for _ in range(3):  # an out-of-range read would not show on every call
            assert max(max_abs_diff(runner(batch), want).values()) <= 1e-4


# the kernels need widths in whole 16-lane vectors: one layer per stack, 2 heads of 16
KERNEL_NET = dict(hidden=32, heads=2, gate_hidden=16, ffn_mult=2, dropout=0.0,
                  temporal_layers=1, social_layers=1, mode_layers=1)


@pytest.fixture(scope="module")
def kernel_package(scenes, tmp_path_factory):
    """An AOTInductor package whose encoder and attention stacks call mfp's C kernels (the
    default, export.aoti.native_kernels): (network, report, package path)."""
    if NO_AOTI is not None:
        pytest.skip(NO_AOTI)
    if native.unavailable() is not None:
        pytest.skip(f"mfp's kernels cannot be built here: {native.unavailable()}")
    torch.manual_seed(2)
    kernel_net = _trained(MFPNet(**KERNEL_NET))
    out = tmp_path_factory.mktemp("aoti_kernels")
    report = run_export(kernel_net, scenes, composed("export", "formats=[aoti]"), out)
    return kernel_net, report, out / "model.aoti.pt2"


def test_aoti_package_calls_the_kernels_and_matches_eager(kernel_package, scenes) -> None:
    kernel_net, report, path = kernel_package
    entry = report["files"]["aoti"]
    assert entry["ok"] and entry["native_kernels"] is True
    runner = AotiRunner(path)
    assert runner.native_kernels and runner.metadata["mfp.native_kernels"] == "1"
    for batch in (collate_scenes(scenes[3:4]), collate_scenes(scenes)):
        with torch.inference_mode():
            want = kernel_net(batch)
        assert max(max_abs_diff(runner(batch), want).values()) <= 1e-4


def test_the_portable_trace_has_standard_operators_only(kernel_package, scenes) -> None:
    """native_kernels=False (and ONNX, torch.export's .pt2) trace the composed operators; with
    them the program holds one call of the network's kernel."""
    kernel_net = kernel_package[0]
    example = collate_scenes(scenes[:2])
    assert not calls_native_kernels(trace_program(kernel_net, example))
    ops = [str(n.target) for n in trace_program(kernel_net, example, native_kernels=True).graph.nodes
           if n.op == "call_function" and str(n.target).startswith("mfp.")]
    assert ops == ["mfp.trunk.default"]


def test_a_kernel_package_without_the_library_is_refused_with_the_fix(kernel_package,
                                                                     monkeypatch) -> None:
    monkeypatch.setattr(native, "unavailable", lambda: "no C compiler on PATH")
    with pytest.raises(AotiPackageError, match="calls mfp's C kernels.*native_kernels=false"):
        AotiRunner(kernel_package[2])


def test_aoti_bench_backend_times_the_package_beside_eager(aoti_exported, scenes,
                                                           tiny_net, tmp_path) -> None:
    from mfp.bench.report import format_table

    cfg = composed("bench", "backend=aoti", f"aoti_path={aoti_exported[1]}", "warmup=1",
                   "iters=2", "batch_sizes=[1,3]", "agents=4", f"threads={torch.get_num_threads()}",
                   "sweep_agents=[2,6]", "sweep_iters=2")
    report = run_bench(tiny_net, scenes, cfg, tmp_path)
    assert "error" not in report["backend"] and "warning" not in report["backend"]
    assert report["backend"]["aoti_path"] == str(aoti_exported[1])
    for bs in ("1", "3"):
        timings = report["batches"][bs]["timings"]
        assert set(timings) == {"model[aoti]", "model[eager]"}
        assert timings["model[aoti]"]["median_ms"] > 0
    # dynamic axes: the agent sweep runs the same package beside eager, and fits both
    assert [r["agents"] for r in report["sweep"]["rows"]] == [2, 6]
    assert all(set(r["timings"]) == {"model[aoti]", "model[eager]"} for r in report["sweep"]["rows"])
    assert set(report["sweep"]["fit"]) == {"model[aoti]", "model[eager]"}
    assert "model[aoti]" in format_table(report)


@pytest.fixture
def no_compiler():
    """Inductor searching only for a C++ compiler that does not exist."""
    from torch._inductor import config

    with config.patch({"cpp.cxx": ("/nonexistent/c++",)}):
        yield


def test_aoti_bench_backend_compiles_when_no_package_is_given(tiny_net, scenes, tmp_path,
                                                              no_compiler) -> None:
    """Without aoti_path the backend compiles (here: the compiler is missing, so the backend
    fails, is reported with the reason and eager is still timed)."""
    cfg = composed("bench", "backend=aoti", "warmup=1", "iters=2", "batch_sizes=[2]",
                   "agents=4", "threads=1")
    report = run_bench(tiny_net, scenes, cfg, tmp_path)
    assert "C++ compiler" in report["backend"]["error"]
    assert set(report["batches"]["2"]["timings"]) == {"model[eager]"}


def test_missing_compiler_is_reported_with_the_fix(tiny_net, scenes, tmp_path,
                                                   no_compiler) -> None:
    reason = aoti_available()
    assert reason is not None and "apt-get install g++" in reason and "CXX" in reason
    with pytest.raises(AotiUnavailableError, match="needs a C\\+\\+ compiler"):
        export_aoti(tiny_net, collate_scenes(scenes[:2]), tmp_path / "m.aoti.pt2",
                    aoti_options(True, False, None))
    report = run_export(tiny_net, scenes, composed("export", "formats=[aoti]"), tmp_path)
    assert "C++ compiler" in report["files"]["aoti"]["skipped"]
    assert not (tmp_path / "model.aoti.pt2").exists()


def test_damaged_or_foreign_package_is_refused_with_the_fix(aoti_exported, scenes,
                                                            tmp_path) -> None:
    good = aoti_exported[1].read_bytes()
    truncated = tmp_path / "truncated.aoti.pt2"
    truncated.write_bytes(good[: len(good) // 2])
    noise = tmp_path / "noise.aoti.pt2"
    noise.write_bytes(b"not a zip archive" * 100)
    for path in (truncated, noise):
        with pytest.raises(AotiPackageError, match="not a loadable AOTInductor package.*task=export"):
            AotiRunner(path)
    with pytest.raises(AotiPackageError, match="no such AOTInductor package"):
        AotiRunner(tmp_path / "absent.aoti.pt2")
    # a batch of other time settings never reaches the compiled code
    batch = collate_scenes(scenes[:2])
    batch.hist = batch.hist[:, :, :12]
    with pytest.raises(AotiPackageError, match="input hist .* takes float32 \\[B, A, 20, 4\\]"):
        AotiRunner(aoti_exported[1])(batch)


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
