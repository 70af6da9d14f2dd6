"""Deployable exports of a trained network (`task=export`): ONNX, TorchScript, torch.export and
an AOTInductor package.

The network's input is a `SceneBatch`; exported graphs take its four model-relevant tensors
instead (`TensorInputs`) and return `(traj, vel, logits)`:

    hist [B, A, T_h, F] float32, hist_mask [B, A, T_h] bool, agent_mask [B, A] bool,
    agent_type [B, A] int64  ->  traj [B, K, T_f, 2], vel [B, K, T_f, 2], logits [B, K]

Batch (B) and agent (A) axes are dynamic in every file. `run_export` writes

    model.onnx        ONNX (torch.onnx dynamo exporter, onnxscript); runs in onnxruntime
    model.ts          TorchScript (torch.jit.trace; the forward has no data-dependent control
                      flow, so the trace is the whole program)
    model.pt2         torch.export program (torch.export.load(...).module())
    model.aoti.pt2    AOTInductor package: the network traced by torch.export and compiled
                      ahead of time to a C++ shared library (needs a C++ compiler to build;
                      `AotiRunner(path)` runs it). By default (`export.aoti.native_kernels`)
                      the network is one call of mfp's C kernel, the eager network's fastest
                      path, so running it needs mfp and a C compiler (the
                      kernel library is built on first use); with `native_kernels=false` it is
                      the standard operators of model.pt2, and runs with torch alone
    export.json       the parity report: max |exported - eager| per output and file, on padded
                      batches of real scenes of a shape different from the one traced

and fails (`ExportParityError`) when a file differs from eager by more than `export.atol`.
`onnx` / `onnxruntime` / `onnxscript` are the optional extra `export` (`pip install -e .[export]`);
without them ONNX is reported as skipped with the reason, and so is AOTInductor without a C++
compiler (`aoti_available`). `run_export` takes a built network and scenes; building them from a
config is `mfp.tasks.export`'s job.

AOTInductor notes. The package's kernels are OpenMP loops with the thread count fixed at compile
time (`export.aoti.threads`, recorded in the package's metadata with the input signature, which
`AotiRunner` checks every batch against: a wrong shape would otherwise reach unchecked C++).
(Inductor's vectorised CPU argmax over byte tensors is wrong in torch 2.13 on AVX-512: it can
read indices past their lanes and abort the process. The network therefore takes its argmax on
int32, `mfp.model.frequency.fill_unobserved`, for every backend.)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from contextlib import nullcontext
from pathlib import Path

import torch
from torch import Tensor, nn

from mfp.data.batch import Scene, SceneBatch, collate_scenes
from mfp.model import native

INPUT_NAMES = ("hist", "hist_mask", "agent_mask", "agent_type")
# scenes in the batch the exporters trace: two, so no size-1 axis gets specialised
EXAMPLE_SCENES = 2
# run_export's files: model.onnx, model.ts, model.pt2, model.aoti.pt2
FORMATS = ("onnx", "torchscript", "export", "aoti")
AOTI_FILE = "model.aoti.pt2"
OUTPUT_NAMES = ("traj", "vel", "logits")


class ExportParityError(RuntimeError):
    """An exported file disagrees with the eager network by more than the tolerance."""


class AotiUnavailableError(RuntimeError):
    """AOTInductor cannot compile here (no working C++ compiler)."""


class AotiPackageError(RuntimeError):
    """A file that is not a loadable AOTInductor package of an mfp network, or a batch that does
    not fit the package's input signature."""


class TensorInputs(nn.Module):
    """`net` behind a tensors-only signature, the form exporters trace."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, hist: Tensor, hist_mask: Tensor, agent_mask: Tensor,
                agent_type: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b = hist.shape[0]
        batch = SceneBatch(hist=hist, hist_mask=hist_mask, agent_mask=agent_mask,
                           agent_type=agent_type, origin=hist.new_zeros(b, 2),
                           heading=hist.new_zeros(b), scene_id=[], maneuver=agent_type[:, 0])
        out = self.net(batch)
        return out["traj"], out["vel"], out["logits"]


def batch_inputs(batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    return batch.hist, batch.hist_mask, batch.agent_mask, batch.agent_type


def _dims(max_batch: int = 4096, max_agents: int = 1024) -> tuple[dict, ...]:
    b = torch.export.Dim("B", min=1, max=max_batch)
    a = torch.export.Dim("A", min=1, max=max_agents)
    return ({0: b, 1: a},) * 4


def onnx_available() -> str | None:
    """None when ONNX export and onnxruntime can run, else the reason they cannot."""
    missing = []
    for name in ("onnx", "onnxruntime", "onnxscript"):
        try:
            __import__(name)
        except ImportError:
            missing.append(name)
    if missing:
        return (f"{', '.join(missing)} not installed: pip install -e '.[export]' "
                "(or pip install onnx onnxruntime onnxscript)")
    return None


def trace_program(net: nn.Module, example: SceneBatch,
                  native_kernels: bool = False) -> torch.export.ExportedProgram:
    """torch.export of `net` with symbolic batch and agent axes; with `native_kernels` the
    program calls mfp's C kernels as operators (`mfp.model.native.graph_kernels`: an MFPNet is
    one `mfp::trunk`) where the network's shapes allow, else it holds only standard operators
    (what ONNX and a portable package need)."""
    wrapped = TensorInputs(net).eval()
    with torch.no_grad(), (native.graph_kernels() if native_kernels else nullcontext()):
        return torch.export.export(wrapped, batch_inputs(example), dynamic_shapes=_dims(),
                                   strict=False)


def calls_native_kernels(program: torch.export.ExportedProgram) -> bool:
    """Whether `program` calls mfp's C kernels (operators of the `mfp` namespace)."""
    return any(node.op == "call_function" and str(node.target).startswith("mfp.")
               for node in program.graph.nodes)


def export_onnx(net: nn.Module, example: SceneBatch, path: str | Path, opset: int = 18,
                program: torch.export.ExportedProgram | None = None) -> Path:
    """Write `net` as ONNX with dynamic batch and agent axes (the dynamo exporter, from
    `program` when one was already traced)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    program = program if program is not None else trace_program(net, example)
    with torch.no_grad():
        onnx_program = torch.onnx.export(
            program, dynamo=True, input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES), opset_version=opset, optimize=True, verbose=False,
        )
    onnx_program.save(str(path))
    return path


def aoti_available() -> str | None:
    """None when AOTInductor can compile here, else the reason it cannot (with the fix)."""
    from torch._inductor import config, exc
    from torch._inductor.cpp_builder import get_cpp_compiler

    try:
        get_cpp_compiler()
    except exc.InvalidCxxCompiler as err:
        return (f"AOTInductor needs a C++ compiler ({err}): install one (apt-get install g++) or "
                f"point the CXX environment variable at one; searched {config.cpp.cxx}")
    return None


def aoti_options(freezing: bool, max_autotune: bool, threads: int | None) -> dict:
    """Inductor options of an AOTInductor compile (the C++ wrapper is implied by AOTI):

    - `freezing`: weights become constants, so inductor folds them and prepacks the linears
      for oneDNN with bias / pointwise post-ops fused (the package is inference only anyway).
    - `max_autotune`: benchmark GEMM templates against the library kernels per shape.
    - `threads`: OpenMP threads compiled into every kernel (None: `torch.get_num_threads()`).
    """
    return {"freezing": bool(freezing), "max_autotune": bool(max_autotune),
            "cpp.threads": int(threads) if threads else torch.get_num_threads()}


def _signature(example: SceneBatch) -> dict:
    """Dtype and fixed trailing sizes per input: what a package can check a batch against."""
    return {name: {"dtype": str(t.dtype).removeprefix("torch."), "trailing": list(t.shape[2:])}
            for name, t in zip(INPUT_NAMES, batch_inputs(example))}


def export_aoti(net: nn.Module, example: SceneBatch, path: str | Path, options: Mapping,
                program: torch.export.ExportedProgram | None = None, *,
                native_kernels: bool = True) -> Path:
    """Compile `net` into an AOTInductor package at `path` (written to a temporary name and
    renamed, so a crash never leaves a half-written package).

    options: inductor options, e.g. `aoti_options(...)`. `native_kernels`: the package calls
    mfp's C kernel for the network (its own trace; running it then needs `mfp.model.native`
    importable and its library, built on first use with the machine's C compiler), where the
    library builds here; False: standard operators only, from
    `program` when already traced (a package that runs with torch alone). The package's
    metadata says which (`mfp.native_kernels`). Raises AotiUnavailableError without a C++
    compiler (before the trace, which costs seconds).
    """
    if (reason := aoti_available()) is not None:
        raise AotiUnavailableError(reason)
    path = Path(path)
    if path.suffix != ".pt2":
        raise ValueError(f"{path}: an AOTInductor package must end in .pt2")
    path.parent.mkdir(parents=True, exist_ok=True)
    if native_kernels and native.unavailable() is None:
        program = trace_program(net, example, native_kernels=True)
    elif program is None or calls_native_kernels(program):
        program = trace_program(net, example)
    configs = dict(options)
    threads = int(configs.get("cpp.threads", -1))
    metadata = {"mfp.inputs": json.dumps(_signature(example)), "mfp.torch": torch.__version__,
                "mfp.threads": str(threads if threads > 0 else torch.get_num_threads()),
                "mfp.native_kernels": "1" if calls_native_kernels(program) else "0"}
    configs["aot_inductor.metadata"] = metadata
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.pt2")
    try:
        with torch.no_grad():
            torch._inductor.aoti_compile_and_package(program, package_path=str(tmp),
                                                     inductor_configs=configs)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def export_torchscript(net: nn.Module, example: SceneBatch, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapped = TensorInputs(net).eval()
    with torch.no_grad():
        traced = torch.jit.trace(wrapped, batch_inputs(example), check_trace=False)
    traced.save(str(path))
    return path


def export_program(net: nn.Module, example: SceneBatch, path: str | Path,
                   program: torch.export.ExportedProgram | None = None) -> Path:
    """torch.export with symbolic batch and agent axes, saved as .pt2."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    program = program if program is not None else trace_program(net, example)
    torch.export.save(program, str(path))
    return path


class OnnxRunner:
    """Runs an ONNX file with onnxruntime on `SceneBatch`es; returns torch outputs.

    Session: every graph optimisation (ORT_ENABLE_ALL: constant folding, node fusions such as
    MatMul + Add -> Gemm, LayerNormalization, Gelu), sequential execution (the graph is one
    chain; parallel execution only adds scheduling), `threads` intra-op threads (the bench's
    thread count) and one inter-op thread. `spinning=False` (default) lets idle worker
    threads sleep instead of spinning: on a shared CPU (and when the bench interleaves eager
    and onnxruntime runs) spinning threads steal the cores; True trades that for wake-up
    latency.
    """

    def __init__(self, path: str | Path, threads: int | None = None, *,
                 spinning: bool = False) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning",
                                         "1" if spinning else "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.settings = {"graph_optimization_level": "ORT_ENABLE_ALL",
                         "execution_mode": "ORT_SEQUENTIAL",
                         "intra_op_num_threads": int(threads) if threads else None,
                         "inter_op_num_threads": 1 if threads else None,
                         "allow_spinning": bool(spinning)}

    def __call__(self, batch: SceneBatch) -> dict[str, Tensor]:
        feed = {name: t.numpy() for name, t in zip(INPUT_NAMES, batch_inputs(batch))}
        outs = self.session.run(list(OUTPUT_NAMES), feed)
        return {name: torch.from_numpy(o) for name, o in zip(OUTPUT_NAMES, outs)}


class ModuleRunner:
    """Runs a TorchScript / torch.export module (tensor signature) on `SceneBatch`es."""

    def __init__(self, module) -> None:
        self.module = module

    def __call__(self, batch: SceneBatch) -> dict[str, Tensor]:
        with torch.inference_mode():
            outs = self.module(*batch_inputs(batch))
        return dict(zip(OUTPUT_NAMES, outs))


class AotiRunner:
    """Runs an AOTInductor package (`export_aoti`) on `SceneBatch`es; needs no config and no
    network code: torch alone for a package of standard operators, and mfp's kernel library
    (`mfp.model.native`, which registers their operators; built on first use with the
    machine's C compiler) for one that calls them (`native_kernels`, from its metadata).

    Each batch is checked against the input signature stored in the package (dtypes, T_h, F):
    the compiled code does not check its inputs. `threads`: the OpenMP threads compiled into the
    kernels; `metadata`: the package's metadata (torch version it was built with, ...).
    """

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        fix = "rebuild it: python -m mfp.run task=export export.formats=[aoti] ckpt_path=..."
        if not path.is_file():
            raise AotiPackageError(f"{path}: no such AOTInductor package; {fix}")
        try:
            model = torch._inductor.aoti_load_package(str(path))
            self.metadata = dict(model.get_metadata())
        except Exception as err:  # the loader raises bare RuntimeErrors from C++
            raise AotiPackageError(f"{path} is not a loadable AOTInductor package "
                                   f"({str(err).splitlines()[0][:300]}); {fix}") from err
        if "mfp.inputs" not in self.metadata:
            raise AotiPackageError(f"{path}: an AOTInductor package without mfp's input "
                                   f"signature (not written by mfp.export); {fix}")
        self.native_kernels = self.metadata.get("mfp.native_kernels") == "1"
        if self.native_kernels and (reason := native.unavailable()) is not None:
            raise AotiPackageError(
                f"{path} calls mfp's C kernels, which cannot be built here ({reason}); install "
                f"a C compiler, or rebuild the package without them: python -m mfp.run "
                f"task=export export.formats=[aoti] export.aoti.native_kernels=false ckpt_path=...")
        self.path = path
        self.signature = json.loads(self.metadata["mfp.inputs"])
        self.threads = int(self.metadata["mfp.threads"])
        self._run = model.loader.boxed_run  # flat tensors in and out: no pytree work per call

    def check(self, inputs: Sequence[Tensor]) -> None:
        for name, t in zip(INPUT_NAMES, inputs):
            want = self.signature[name]
            if str(t.dtype).removeprefix("torch.") != want["dtype"] or \
                    list(t.shape[2:]) != want["trailing"] or t.device.type != "cpu":
                raise AotiPackageError(
                    f"{self.path}: input {name} is {t.dtype} {list(t.shape)} on {t.device}; the "
                    f"package takes {want['dtype']} [B, A, {', '.join(map(str, want['trailing']))}]"
                    " on cpu (a network trained with other time settings needs its own package)")

    def __call__(self, batch: SceneBatch) -> dict[str, Tensor]:
        inputs = batch_inputs(batch)
        self.check(inputs)
        return dict(zip(OUTPUT_NAMES, self._run(list(inputs))))


def max_abs_diff(got: dict[str, Tensor], want: dict[str, Tensor]) -> dict[str, float]:
    return {k: float((got[k].float() - want[k].float()).abs().max()) for k in OUTPUT_NAMES}


def parity_batches(scenes: Sequence[Scene], sizes: Sequence[int] = (5, 3)) -> list[SceneBatch]:
    """Padded batches of scenes with different agent counts (the most unequal first)."""
    order = sorted(range(len(scenes)), key=lambda i: scenes[i].num_agents)
    batches, start = [], 0
    for size in sizes:
        pick = order[start:start + size - 1] + [order[-1 - len(batches)]]
        start += size - 1
        batches.append(collate_scenes([scenes[i] for i in pick]))
    return batches


def run_export(net: nn.Module, scenes, cfg: Mapping, out_dir: str | Path) -> dict:
    """Export `net` to the formats in `cfg["formats"]` and check parity on real scenes.

    cfg: the `export` block of the composed config as a plain dict (`formats`, `atol`,
    `opset`, `aoti`; no defaults here). Returns the parity report, also written to
    `out_dir/export.json`; raises `ExportParityError` when a file is off by more than `atol`.
    """
    missing = [k for k in ("formats", "atol", "opset", "aoti") if k not in cfg]
    if missing:
        raise ValueError(f"export config lacks {missing}: pass the `export` block of the composed "
                         "config (conf/config.yaml)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenes = list(scenes) if not isinstance(scenes, list) else scenes
    formats, atol, opset = list(cfg["formats"]), float(cfg["atol"]), int(cfg["opset"])
    if unknown := [f for f in formats if f not in FORMATS]:
        raise ValueError(f"export.formats: {unknown} not among {list(FORMATS)}")
    net = net.eval()
    example = collate_scenes(scenes[:EXAMPLE_SCENES])
    checks = parity_batches(scenes)
    with torch.inference_mode():
        eager = [net(b) for b in checks]
    report = {"atol": atol, "torch": torch.__version__, "files": {},
              "check_batches": [list(b.hist.shape[:2]) for b in checks],
              "example_batch": list(example.hist.shape[:2])}
    # one torch.export trace serves the .pt2 file, the ONNX exporter and a package of standard
    # operators (a package with the kernels traces its own; export_aoti traces what it lacks)
    program = trace_program(net, example) if {"onnx", "export"} & set(formats) else None
    aoti = cfg["aoti"]
    options = aoti_options(aoti["freezing"], aoti["max_autotune"], aoti["threads"])
    writers = {
        "onnx": ("model.onnx", lambda p: export_onnx(net, example, p, opset, program),
                 OnnxRunner),
        "torchscript": ("model.ts", lambda p: export_torchscript(net, example, p),
                        lambda p: ModuleRunner(torch.jit.load(str(p)))),
        "export": ("model.pt2", lambda p: export_program(net, example, p, program),
                   lambda p: ModuleRunner(torch.export.load(str(p)).module())),
        "aoti": (AOTI_FILE, lambda p: export_aoti(net, example, p, options, program,
                                                  native_kernels=bool(aoti["native_kernels"])),
                 AotiRunner),
    }
    skipped = {"onnx": onnx_available, "aoti": aoti_available}
    failed = []
    for fmt in formats:
        name, write, load = writers[fmt]
        if fmt in skipped and (reason := skipped[fmt]()) is not None:
            report["files"][fmt] = {"skipped": reason}
            continue
        t0 = time.perf_counter()
        path = write(out_dir / name)
        runner = load(path)
        diffs = [max_abs_diff(runner(b), e) for b, e in zip(checks, eager)]
        worst = max(max(d.values()) for d in diffs)
        report["files"][fmt] = {"path": str(path), "bytes": path.stat().st_size,
                                "seconds": round(time.perf_counter() - t0, 2),
                                "max_abs_diff": worst, "per_batch": diffs, "ok": worst <= atol}
        if fmt == "aoti":
            report["files"][fmt]["inductor_options"] = options
            report["files"][fmt]["native_kernels"] = runner.native_kernels
        if worst > atol:
            failed.append(f"{fmt} ({worst:.2e})")
    (out_dir / "export.json").write_text(json.dumps(report, indent=2))
    for fmt, entry in report["files"].items():
        shown = entry.get("skipped") or f"max |diff| {entry['max_abs_diff']:.2e} -> {entry['path']}"
        print(f"{fmt:12s} {shown}")
    if failed:
        raise ExportParityError(f"exports differ from eager by more than {atol}: "
                                f"{', '.join(failed)}; see {out_dir / 'export.json'}")
    return report
