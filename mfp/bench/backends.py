"""The backends a network is timed on: eager PyTorch, torch.compile (inductor), onnxruntime and
an AOTInductor package.

- `eager`: the network's forward as it is (optionally under CPU bf16 autocast).
- `compile`: `torch.compile(net, dynamic=False)`, traced with mfp's C kernels as operators
  (`mfp.model.native.graph_kernels`), one specialised graph per input shape, so each
  batch size compiles on its first call; `first_calls` times that call apart (`compile_s`), and
  a graph that fails to compile is reported and dropped, never timed. `compile_options` maps the
  `compile_*` keys of the bench config to inductor options.
- `onnxruntime`: the network exported to ONNX with `mfp.export` (or `bench.onnx_path`), run in
  an onnxruntime session with every graph optimisation and `bench.threads` intra-op threads.
- `aoti`: the network compiled ahead of time by AOTInductor (`mfp.export.export_aoti`, the
  network one call of mfp's C kernel by default, dynamic
  batch and agent axes: one compile serves every batch size and the agent sweep), or the package
  at `bench.aoti_path`; run by `mfp.export.AotiRunner`. The compile is timed apart
  (`backend.compile_s`); its inductor options are the `compile_*` keys' (the C++ wrapper is
  implied), with `bench.threads` OpenMP threads compiled in.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import nn

from mfp.bench.timing import Runner
from mfp.data.batch import Scene, SceneBatch, collate_scenes
from mfp.export import AotiRunner, OnnxRunner, export_aoti, export_onnx, onnx_available
from mfp.model import native

BACKENDS = ("eager", "compile", "onnxruntime", "aoti")
# compiled runners: the first call per shape compiles; its time goes into the batch entry under
# the second key, and a failure into the backend's report under the third
COMPILED = (("model[compile]", "compile_s", "error"),
            ("model[compile-bf16]", "compile_bf16_s", "model[compile-bf16] error"))


def compile_options(cfg: Mapping) -> dict:
    """Inductor options of the `compile` backend (a `torch.compile(options=...)` dict, which
    every recompile of the compiled model inherits, unlike a one-off config patch):

    - `compile_mode` (null, max-autotune-no-cudagraphs, ...): expanded to that mode's options
      (`torch._inductor.list_mode_options`), since torch.compile takes a mode or options.
    - `compile_freezing`: weights become constants, so inductor constant-folds them and
      prepacks the linears for oneDNN with bias / pointwise post-ops fused; inference only (the
      bench runs under inference_mode), and the compiled copy stops seeing later weight updates.
    - `compile_cpp_wrapper`: the generated graph is called from C++ instead of a Python
      wrapper, less host overhead per kernel, which is what dominates at batch 1.
    """
    options: dict = {}
    if cfg["compile_mode"]:
        import torch._inductor  # heavy (the whole compiler stack): only when a mode is named

        options.update(torch._inductor.list_mode_options(cfg["compile_mode"]))
    if cfg["compile_freezing"]:
        options["freezing"] = True
    if cfg["compile_cpp_wrapper"]:
        options["cpp_wrapper"] = True
    return options


def eager_runner(net: nn.Module, bf16: bool = False) -> Runner:
    """`net`'s forward, under CPU bf16 autocast when `bf16`."""
    def run(batch: SceneBatch) -> dict:
        if bf16:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return net(batch)
        return net(batch)
    return run


def make_runner(net: nn.Module, backend: str, cfg: Mapping, scenes: Sequence[Scene],
                out_dir: Path, *, bf16: bool = False) -> tuple[Runner, dict]:
    """The forward of `net` on `backend` (`bf16`: under CPU bf16 autocast; eager and compile
    only), and facts about it for the report."""
    if backend == "eager":
        return eager_runner(net, bf16=bf16), {}
    if backend == "compile":
        options = compile_options(cfg)
        compiled = torch.compile(net, dynamic=False, options=options or None)
        inner = eager_runner(compiled, bf16=bf16)

        def run(batch: SceneBatch) -> dict:
            # traced (on each shape's first call) with mfp's kernels as operators, as eager
            # runs them (mfp.model.native.graph_kernels)
            with native.graph_kernels():
                return inner(batch)

        return run, {"compile_mode": cfg["compile_mode"], "inductor_options": options,
                     "dynamic": False, "native_kernels": native.unavailable() is None}
    if backend == "onnxruntime":
        if (reason := onnx_available()) is not None:
            raise RuntimeError(f"bench.backend=onnxruntime needs ONNX: {reason}")
        path = cfg["onnx_path"]
        if not path:
            path = export_onnx(net, collate_scenes(list(scenes[:2])), out_dir / "model.onnx")
        import onnxruntime  # optional extra `export`: only for its version here

        runner = OnnxRunner(path, cfg["threads"], spinning=bool(cfg["onnx_spinning"]))
        return runner, {"onnx_path": str(path), "onnxruntime": onnxruntime.__version__,
                        "session": runner.settings}
    if backend == "aoti":
        return aoti_runner(net, cfg, scenes, out_dir)
    raise ValueError(f"bench.backend={backend!r} is not one of {', '.join(BACKENDS)}")


def aoti_runner(net: nn.Module, cfg: Mapping, scenes: Sequence[Scene],
                out_dir: Path) -> tuple[Runner, dict]:
    """The AOTInductor package of `net` (compiled into `out_dir`, or `bench.aoti_path`)."""
    facts: dict = {}
    path = cfg["aoti_path"]
    if not path:
        options = {k: v for k, v in compile_options(cfg).items() if k != "cpp_wrapper"}
        options["cpp.threads"] = int(cfg["threads"])
        t0 = time.perf_counter()
        path = export_aoti(net, collate_scenes(list(scenes[:2])), out_dir / "model.aoti.pt2",
                           options)
        facts = {"compile_s": round(time.perf_counter() - t0, 1), "inductor_options": options}
    runner = AotiRunner(path)
    if runner.threads != int(cfg["threads"]):
        facts["warning"] = (f"{path} was compiled for {runner.threads} threads, the bench runs "
                            f"{cfg['threads']}: its kernels use {runner.threads}")
    return runner, {"aoti_path": str(path), "threads_compiled": runner.threads,
                    "package_torch": runner.metadata.get("mfp.torch"), **facts}


def error_text(err: BaseException) -> str:
    """`Type: first line of the message`, short enough for a table and bench.json."""
    return f"{type(err).__name__}: {err}".splitlines()[0][:500]


def first_calls(runners: dict[str, Runner], batch: SceneBatch, entry: dict, info: dict,
                compiled: Sequence[tuple[str, str, str]] = COMPILED) -> None:
    """Time each compiled runner's first call on `batch` into `entry`; one that fails is
    reported in `info` and dropped from `runners` (also for the later batch sizes), so the
    other runners still time. `compiled`: (runner name, entry key, error key) per runner."""
    for name, key, error_key in compiled:
        if name not in runners:
            continue
        t0 = time.perf_counter()
        try:
            with torch.inference_mode():
                runners[name](batch)
        except Exception as err:  # noqa: BLE001 - report, keep timing the others
            info[error_key] = error_text(err)
            runners.pop(name)
            continue
        entry[key] = round(time.perf_counter() - t0, 1)
