"""Latency / throughput protocol (`task=bench`, config group `bench`), the paper's Table 3 made
measurable on the user's own hardware.

Protocol (fixed; knobs in `conf/bench/default.yaml`):
- `torch.set_num_threads(threads)`, everything under `torch.inference_mode()`.
- Batches are built from real scenes of the configured data set with `collate_scenes` (padded,
  masks as in training). With `agents: N` only scenes with >= N agents are used, each cut to
  its target and N - 1 nearest neighbours at the current step, so a batch of 32 is 32 x N
  agents with no padding (the paper's peers are quoted at about 17 agents per scene);
  `agents: null` takes scenes as they come (a batch pads to its largest scene).
- Per batch size: `warmup` untimed forwards, then `iters` (>= 100 by default) timed forwards,
  each timed on its own with `time.perf_counter`; median and p90 latency, scenes/s = B / median.
  Models passed in `others` (ablations, baselines) are timed in the same loop, round-robin per
  iteration, so machine load hits every model alike and the reported ratios are side by side.
- Forward FLOPs from `torch.utils.flop_counter.FlopCounterMode` (matmuls and attention; the
  element-wise work is not counted), achieved GFLOP/s = FLOPs / median latency, against the
  CPU's fp32 peak = physical cores x FMA units x fp32 lanes x 2 x clock. The CPU is read from
  /proc/cpuinfo: lanes 16 with avx512f, 8 with avx2+fma, 4 otherwise; 2 FMA units per core is
  an assumption (true of Xeon Skylake-SP and later server cores, stated in bench.json); the
  clock is the nominal "cpu MHz", not turbo.
- Peak memory: the process's peak resident set (`ru_maxrss`) after each stage.
- Allocator: `mfp.run` (and `python -m mfp.bench`) tune glibc malloc first
  (`mfp.runtime.tune_malloc`, `runtime.tune_malloc: false` to skip), so freed tensors are reused
  instead of page-faulted in again each forward; bench.json says which (`malloc`), and
  `benchmarks/allocator.py` measures the difference.
- Backends: `eager`; `compile` (torch.compile, inductor, `dynamic=False`: every batch size
  compiles its own graph on its first call, reported as `compile_s` and kept out of the
  latencies; `compile_freezing` / `compile_cpp_wrapper` / `compile_mode` pick the inductor
  options, see `compile_options`; any failure is caught and reported); `onnxruntime` (exports
  ONNX with `mfp.export` unless `onnx_path` is given, then runs it in a session with every
  graph optimisation, sequential execution and `threads` intra-op threads; `onnx_spinning`);
  `bf16: true` also times eager under CPU bf16 autocast (with the compile backend, a compiled
  graph under autocast as well, `model[compile-bf16]`) and reports its speed-up and the
  minADE / minFDE (Argoverse convention, K = all modes) of both precisions on the scenes.
- `sweep_agents`: batch-1 latency against the number of agents per scene (scenes are grown past
  their own size with agents borrowed from other scenes: a cost curve, not a data set), plotted
  to `sweep.png`. `train: true` adds forward + backward throughput at `train_batch`.

`run_bench(net, scenes, cfg, out_dir)` prints a table and writes `bench.json`; cfg is a plain
dict. `python -m mfp.bench --help` runs it stand-alone on a default or overridden MFPNet.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from mfp.data.batch import Scene, SceneBatch, collate_scenes
from mfp.runtime import malloc_state, tune_malloc

DEFAULTS: dict = {
    "backend": "eager",
    "threads": 2,
    "warmup": 10,
    "iters": 100,
    "batch_sizes": [1, 32, 64],
    "agents": 17,
    "sweep_agents": [],
    "sweep_iters": 30,
    "train": False,
    "train_batch": 64,
    "train_iters": 20,
    "train_dt": 0.1,
    "bf16": False,
    "onnx_path": None,
    "compile_mode": None,
    "compile_freezing": False,
    "compile_cpp_wrapper": True,
    "onnx_spinning": False,
}

Runner = Callable[[SceneBatch], dict]


# ----------------------------------------------------------------------------- hardware
def cpu_info() -> dict:
    """CPU model, cores, vector width and the fp32 peak (see the module docstring)."""
    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    fields: dict[str, str] = {}
    cores_seen: set[tuple[str, str]] = set()
    physical, core = "0", "0"
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if key == "physical id":
            physical = value
        elif key == "core id":
            core = value
            cores_seen.add((physical, core))
        fields.setdefault(key, value)
    flags = set(fields.get("flags", "").split())
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cores = min(len(cores_seen) or usable or 1, usable or 1)
    lanes = 16 if "avx512f" in flags else 8 if {"avx2", "fma"} <= flags else 4
    fma_units = 2
    mhz = float(fields.get("cpu MHz", 0.0) or 0.0)
    peak = cores * fma_units * lanes * 2 * mhz / 1e3
    return {
        "model": fields.get("model name", platform.processor() or "unknown"),
        "physical_cores": cores,
        "fp32_lanes": lanes,
        "fma_units_per_core": fma_units,
        "mhz": mhz,
        "amx_bf16": "amx_bf16" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "fp32_peak_gflops": round(peak, 1),
        "peak_assumption": (f"{cores} cores x {fma_units} FMA units (assumed) x {lanes} fp32 lanes "
                            f"x 2 flops x {mhz / 1e3:.2f} GHz (nominal cpu MHz, no turbo)"),
    }


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- scenes
def load_scenes(source: str = "synthetic", num_scenes: int = 512, *, root: str | None = None,
                split: str = "val", **kwargs) -> list[Scene]:
    """The first `num_scenes` scenes of a data source's split, straight from the source (no
    cache): `synthetic` (the embedded generator, Argoverse preset), `argoverse` (`root`: the
    Argoverse 1 folder or .tar.xz; `split_file` for a flat folder), or a cache directory."""
    if Path(source).is_dir() and (Path(source) / "manifest.json").exists():
        from mfp.data.cache import CachedScenes

        ds = CachedScenes(source)
        return [ds[i] for i in range(min(num_scenes, len(ds)))]
    if source == "synthetic":
        from mfp.data.sources.synthetic import SyntheticSource

        src = SyntheticSource(num_scenes={split: num_scenes}, **kwargs)
    elif source == "argoverse":
        from mfp.data.sources.argoverse import ArgoverseSource

        src = ArgoverseSource(root=root, **kwargs)
    else:
        raise ValueError(f"bench source {source!r}: use synthetic, argoverse or a cache directory")
    scenes: list[Scene] = []
    for unit in src.work_units(split):
        scenes.extend(src.load_unit(split, unit))
        if len(scenes) >= num_scenes:
            break
    if not scenes:
        raise ValueError(f"source {source!r} split {split!r} gave no scenes")
    return scenes[:num_scenes]


def _take(scene: Scene, rows: np.ndarray) -> Scene:
    return Scene(hist=scene.hist[rows], hist_mask=scene.hist_mask[rows],
                 agent_type=scene.agent_type[rows], origin=scene.origin, heading=scene.heading,
                 scene_id=scene.scene_id, maneuver=scene.maneuver,
                 fut=None if scene.fut is None else scene.fut[rows],
                 fut_mask=None if scene.fut_mask is None else scene.fut_mask[rows])


def nearest_agents(scene: Scene, n: int) -> Scene:
    """The target and its n - 1 nearest neighbours at the current step (unobserved last)."""
    current = scene.hist[:, -1, :2]
    dist = np.where(scene.hist_mask[:, -1], np.linalg.norm(current, axis=-1), np.inf)
    dist[0] = -1.0
    return _take(scene, np.sort(np.argsort(dist, kind="stable")[:n]))


def scenes_with_agents(scenes: Sequence[Scene], n: int | None) -> list[Scene]:
    if n is None:
        return list(scenes)
    picked = [nearest_agents(s, n) for s in scenes if s.num_agents >= n]
    if not picked:
        most = max(s.num_agents for s in scenes)
        raise ValueError(f"no scene has {n} agents (the largest has {most}); lower bench.agents "
                         "or set it to null")
    return picked


def grown_scene(scenes: Sequence[Scene], n: int) -> Scene:
    """Scene 0 cut or grown to n agents, borrowing neighbours of the other scenes."""
    base = scenes[0]
    if base.num_agents >= n:
        return nearest_agents(base, n)
    parts, have, i = [base], base.num_agents, 1
    while have < n:
        other = scenes[i % len(scenes)]
        rows = np.arange(1, other.num_agents)[: n - have] if other.num_agents > 1 else np.array([0])
        parts.append(_take(other, rows))
        have += len(rows)
        i += 1
    cat = lambda f: None if getattr(base, f) is None else np.concatenate(  # noqa: E731
        [getattr(p, f) for p in parts])
    return Scene(hist=cat("hist"), hist_mask=cat("hist_mask"), agent_type=cat("agent_type"),
                 origin=base.origin, heading=base.heading, scene_id=f"{base.scene_id}+grown{n}",
                 fut=cat("fut"), fut_mask=cat("fut_mask"))


def make_batch(scenes: Sequence[Scene], size: int, offset: int = 0) -> SceneBatch:
    return collate_scenes([scenes[(offset + i) % len(scenes)] for i in range(size)])


# ----------------------------------------------------------------------------- backends
def compile_options(cfg: Mapping) -> dict:
    """Inductor options of the `compile` backend (a `torch.compile(options=...)` dict, which
    every recompile of the compiled model inherits, unlike a one-off config patch):

    - `compile_mode` (null, max-autotune-no-cudagraphs, ...): expanded to that mode's options
      (`torch._inductor.list_mode_options`), since torch.compile takes a mode or options.
    - `compile_freezing` (default false): weights become constants, so inductor constant-folds
      them and prepacks the linears for oneDNN with bias / pointwise post-ops fused; inference
      only (the bench runs under inference_mode), and the compiled copy stops seeing later
      weight updates. Measured about neutral here (batch 32: 0.69x eager vs 0.72x without,
      batch 1 equal; 1 thread), with shorter compiles.
    - `compile_cpp_wrapper` (default true): the generated graph is called from C++ instead of a
      Python wrapper, less host overhead per kernel (batch 1: 0.53x eager vs 0.62x without,
      batch 32: 0.64x vs 0.72x; 1 thread).
    """
    options: dict = {}
    mode = cfg.get("compile_mode")
    if mode:
        import torch._inductor

        options.update(torch._inductor.list_mode_options(mode))
    if cfg.get("compile_freezing"):
        options["freezing"] = True
    if cfg.get("compile_cpp_wrapper"):
        options["cpp_wrapper"] = True
    return options


def eager_runner(net: nn.Module, bf16: bool = False) -> Runner:
    def run(batch: SceneBatch) -> dict:
        if bf16:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return net(batch)
        return net(batch)
    return run


def make_runner(net: nn.Module, backend: str, cfg: dict, scenes: Sequence[Scene],
                out_dir: Path, *, bf16: bool = False) -> tuple[Runner, dict]:
    """The forward of `net` on `backend` (`bf16`: under CPU bf16 autocast; eager and compile
    only), and facts about it for the report."""
    if backend == "eager":
        return eager_runner(net, bf16=bf16), {}
    if backend == "compile":
        options = compile_options(cfg)
        # dynamic=False: one specialised graph per input shape, so batch 1 / 32 / 64 each
        # compile once on their first call (timed apart as compile_s, never as latency)
        compiled = torch.compile(net, dynamic=False, options=options or None)
        return eager_runner(compiled, bf16=bf16), {"compile_mode": cfg.get("compile_mode"),
                                        "inductor_options": options, "dynamic": False}
    if backend == "onnxruntime":
        from mfp.export import OnnxRunner, export_onnx, onnx_available

        reason = onnx_available()
        if reason is not None:
            raise RuntimeError(f"bench.backend=onnxruntime needs ONNX: {reason}")
        path = cfg.get("onnx_path")
        if not path:
            path = export_onnx(net, collate_scenes(list(scenes[:2])), out_dir / "model.onnx")
        import onnxruntime

        runner = OnnxRunner(path, cfg["threads"], spinning=bool(cfg.get("onnx_spinning")))
        return runner, {"onnx_path": str(path), "onnxruntime": onnxruntime.__version__,
                        "session": runner.settings}
    raise ValueError(f"bench.backend={backend!r} is not one of eager, compile, onnxruntime")


# ----------------------------------------------------------------------------- timing
def _stats(times: list[float], batch_size: int) -> dict:
    times_ms = sorted(t * 1e3 for t in times)
    median = statistics.median(times_ms)
    p90 = times_ms[min(len(times_ms) - 1, math.ceil(0.9 * len(times_ms)) - 1)]
    return {"median_ms": round(median, 3), "p90_ms": round(p90, 3),
            "min_ms": round(times_ms[0], 3), "scenes_per_s": round(batch_size * 1e3 / median, 1),
            "iters": len(times_ms)}


def time_runners(runners: Mapping[str, Runner], batch: SceneBatch, warmup: int,
                 iters: int) -> dict[str, dict]:
    """Round-robin timing: iteration i runs every runner once, in a rotated order."""
    names = list(runners)
    times: dict[str, list[float]] = {n: [] for n in names}
    with torch.inference_mode():
        for _ in range(warmup):
            for n in names:
                runners[n](batch)
        for i in range(iters):
            for j in range(len(names)):
                n = names[(i + j) % len(names)]
                t0 = time.perf_counter()
                runners[n](batch)
                times[n].append(time.perf_counter() - t0)
    return {n: _stats(times[n], batch.batch_size) for n in names}


def forward_flops(net: nn.Module, batch: SceneBatch) -> int:
    """Matmul / attention FLOPs of one forward. Counted on the plain Linear path: the flop
    counter knows aten ops only, not the fused oneDNN call (the same matmuls, mfp.model.fused)."""
    from mfp.model.fused import set_fused

    counter = FlopCounterMode(display=False)
    previous = set_fused(False)
    try:
        with torch.inference_mode(), counter:
            net(batch)
    finally:
        set_fused(previous)
    return int(counter.get_total_flops())


def _metrics(out: dict, batch: SceneBatch) -> dict:
    from mfp.metrics.functional import min_ade, min_fde

    fut, valid = batch.fut[:, 0], batch.fut_mask[:, 0]
    k = out["traj"].shape[1]
    probs = out["logits"].float().softmax(-1)
    traj = out["traj"].float()
    return {f"minADE_{k}": float(min_ade(traj, fut, k, probs, best_by="fde", valid=valid)),
            f"minFDE_{k}": float(min_fde(traj, fut, k, probs, valid=valid))}


def bf16_effect(net: nn.Module, scenes: Sequence[Scene], batch_size: int = 64) -> dict:
    """minADE / minFDE of fp32 and bf16-autocast predictions on every scene with a future."""
    labelled = [s for s in scenes if s.fut is not None and s.fut_mask[0].any()]
    if not labelled:
        return {"skipped": "no scene with a future"}
    outs: dict[str, list] = {"fp32": [], "bf16": []}
    batches = [collate_scenes(labelled[i:i + batch_size])
               for i in range(0, len(labelled), batch_size)]
    diff = 0.0
    with torch.inference_mode():
        for b in batches:
            f32 = net(b)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                b16 = net(b)
            diff = max(diff, float((f32["traj"] - b16["traj"].float()).abs().max()))
            outs["fp32"].append(f32)
            outs["bf16"].append(b16)

    def merged(name: str) -> dict:
        return {k: torch.cat([o[k].float() for o in outs[name]]) for k in ("traj", "logits")}

    whole = collate_scenes(labelled)
    res = {name: _metrics(merged(name), whole) for name in outs}
    res["scenes"] = len(labelled)
    res["max_abs_traj_diff_m"] = round(diff, 5)
    return res


def train_throughput(net: nn.Module, batch: SceneBatch, iters: int, dt: float = 0.1,
                     warmup: int = 3) -> dict:
    """Forward + backward (+ zero_grad) per batch, with the training loss when it has futures
    (`dt`: seconds per future step, for the velocity term)."""
    from mfp.losses import TrajectoryLoss

    loss_fn = TrajectoryLoss(dt=dt)
    was_training = net.training
    net.train()

    def step() -> None:
        net.zero_grad(set_to_none=True)
        out = net(batch)
        if batch.fut is not None:
            loss = loss_fn(out, batch.fut, batch.fut_mask)["loss"]
        else:
            loss = sum(v.square().mean() for v in out.values())
        loss.backward()

    for _ in range(warmup):
        step()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    net.train(was_training)
    return _stats(times, batch.batch_size)


def agent_sweep(runner: Runner, scenes: Sequence[Scene], counts: Sequence[int], iters: int,
                warmup: int, out_dir: Path) -> dict:
    rows = []
    for n in counts:
        batch = collate_scenes([grown_scene(scenes, int(n))])
        rows.append({"agents": int(n), **time_runners({"m": runner}, batch, warmup, iters)["m"]})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    xs = [r["agents"] for r in rows]
    ax.plot(xs, [r["median_ms"] for r in rows], "o-", label="median")
    ax.plot(xs, [r["p90_ms"] for r in rows], "--", alpha=0.6, label="p90")
    ax.set_xlabel("agents per scene")
    ax.set_ylabel("latency, one scene (ms)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = out_dir / "sweep.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return {"rows": rows, "plot": str(path)}


# compiled runners: the first call per shape compiles; its time is reported apart, under this key,
# and a failure is reported under the second key of `backend` in bench.json
_COMPILED = (("model[compile]", "compile_s", "error"),
             ("model[compile-bf16]", "compile_bf16_s", "model[compile-bf16] error"))


def _first_calls(runners: dict[str, Runner], batch: SceneBatch, entry: dict, info: dict) -> None:
    """Time each compiled runner's first call into `entry`; one that fails is reported in `info`
    and dropped (also for the later batch sizes), so the other runners still time."""
    for name, key, error_key in _COMPILED:
        if name not in runners:
            continue
        t0 = time.perf_counter()
        try:
            with torch.inference_mode():
                runners[name](batch)
        except Exception as err:  # noqa: BLE001 - report, keep timing the others
            info[error_key] = f"{type(err).__name__}: {err}".splitlines()[0][:500]
            runners.pop(name)
            continue
        entry[key] = round(time.perf_counter() - t0, 1)


# ----------------------------------------------------------------------------- entry point
def run_bench(net: nn.Module, scenes, cfg: dict, out_dir: str | Path,
              others: Mapping[str, nn.Module] | None = None, meta: Mapping | None = None) -> dict:
    """Run the protocol of the module docstring; returns (and writes) the bench.json dict.

    Args:
        net: the model (random or trained weights); forward(SceneBatch) -> dict.
        scenes: real scenes (a list, or a dataset whose items are `Scene`s).
        cfg: plain dict of the `bench` config group (missing keys take `DEFAULTS`).
        out_dir: where bench.json (and sweep.png, model.onnx) go.
        others: more models (ablations, baselines) timed in the same loop as `net` (eager).
        meta: extra top-level keys of bench.json (task=bench: the checkpoint and experiment).
    """
    cfg = {**DEFAULTS, **dict(cfg or {})}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg["threads"]))
    scenes = list(scenes) if not isinstance(scenes, list) else scenes
    pool = scenes_with_agents(scenes, cfg["agents"])
    net = net.eval()
    others = {k: m.eval() for k, m in (others or {}).items()}
    backend = str(cfg["backend"])
    report: dict = {
        **dict(meta or {}),
        "config": {k: cfg[k] for k in DEFAULTS},
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "malloc": malloc_state(),
        "cpu": cpu_info(),
        "load_avg_start": list(os.getloadavg()),
        "scenes": {"given": len(scenes), "used": len(pool),
                   "mean_agents": round(float(np.mean([s.num_agents for s in pool])), 2)},
        "parameters": {"model": sum(p.numel() for p in net.parameters()),
                       **{k: sum(p.numel() for p in m.parameters()) for k, m in others.items()}},
    }
    runners: dict[str, Runner] = {}
    backend_info: dict = {"name": backend}
    try:
        primary, backend_info_extra = make_runner(net, backend, cfg, pool, out_dir)
        backend_info.update(backend_info_extra)
        runners[f"model[{backend}]"] = primary
    except Exception as err:  # a backend that cannot run is reported, eager still runs
        backend_info["error"] = f"{type(err).__name__}: {err}".splitlines()[0][:500]
    if backend != "eager":
        runners["model[eager]"] = eager_runner(net)
    if cfg["bf16"]:
        runners["model[eager-bf16]"] = eager_runner(net, bf16=True)
        if backend == "compile" and "model[compile]" in runners:
            # a graph of its own: inductor fuses the casts into the neighbouring kernels, the
            # cost that makes eager autocast slower than fp32 on small tensors
            runners["model[compile-bf16]"], _ = make_runner(net, "compile", cfg, pool, out_dir,
                                                            bf16=True)
    for name, model in others.items():
        runners[f"{name}[eager]"] = eager_runner(model)
    report["backend"] = backend_info

    report["batches"] = {}
    for bs in cfg["batch_sizes"]:
        batch = make_batch(pool, int(bs))
        entry: dict = {"shape": list(batch.hist.shape[:2])}
        try:
            if backend == "compile":  # compile time is not latency: report it apart
                _first_calls(runners, batch, entry, backend_info)
            timed = time_runners(runners, batch, int(cfg["warmup"]), int(cfg["iters"]))
        except Exception as err:
            if f"model[{backend}]" not in runners or backend == "eager":
                raise
            backend_info["error"] = f"{type(err).__name__}: {err}".splitlines()[0][:500]
            runners.pop(f"model[{backend}]")
            timed = time_runners(runners, batch, int(cfg["warmup"]), int(cfg["iters"]))
        flops = {"model": forward_flops(net, batch),
                 **{k: forward_flops(m, batch) for k, m in others.items()}}
        for name, stats in timed.items():
            base = name.split("[")[0]
            f = flops["model" if base == "model" else base]
            stats["gflops_per_s"] = round(f / stats["median_ms"] / 1e6, 2)
            stats["fraction_of_fp32_peak"] = round(
                stats["gflops_per_s"] / report["cpu"]["fp32_peak_gflops"], 4) \
                if report["cpu"]["fp32_peak_gflops"] else None
        entry.update({"forward_gflops": {k: round(v / 1e9, 4) for k, v in flops.items()},
                      "timings": timed, "peak_rss_mb": round(peak_rss_mb(), 1)})
        ref = timed.get("model[eager]", {}).get("median_ms")
        if ref:
            entry["ratio_to_model_eager"] = {k: round(v["median_ms"] / ref, 3)
                                             for k, v in timed.items()}
        report["batches"][str(bs)] = entry

    if cfg["bf16"]:
        report["bf16"] = bf16_effect(net, pool)
    if cfg["sweep_agents"]:
        main_runner = runners.get(f"model[{backend}]", runners.get("model[eager]"))
        if backend == "compile":  # every new agent count would recompile: sweep eager
            main_runner = eager_runner(net)
        report["sweep"] = agent_sweep(main_runner, scenes, cfg["sweep_agents"],
                                      int(cfg["sweep_iters"]), max(2, int(cfg["warmup"]) // 2),
                                      out_dir)
    if cfg["train"]:
        report["train"] = {"model": train_throughput(net, make_batch(pool, int(cfg["train_batch"])),
                                                     int(cfg["train_iters"]),
                                                     float(cfg["train_dt"]))}
    report["peak_rss_mb"] = round(peak_rss_mb(), 1)
    report["load_avg_end"] = list(os.getloadavg())
    (out_dir / "bench.json").write_text(json.dumps(report, indent=2))
    print(format_table(report))
    return report


def format_table(report: dict) -> str:
    cpu = report["cpu"]
    lines = [f"# {cpu['model']}, {report['threads']} threads, torch {report['torch']}, "
             f"fp32 peak {cpu['fp32_peak_gflops']} GFLOP/s ({cpu['peak_assumption']}); "
             f"load avg {report['load_avg_start'][0]:.2f} -> {report['load_avg_end'][0]:.2f}"]
    if "error" in report["backend"]:
        lines.append(f"# backend {report['backend']['name']} FAILED: {report['backend']['error']}")
    lines.append("| model [backend] | batch x agents | median ms | p90 ms | scenes/s | GFLOP "
                 "| GFLOP/s | % peak | x model[eager] |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for entry in report["batches"].values():
        shape = "x".join(map(str, entry["shape"]))
        for name, s in entry["timings"].items():
            base = name.split("[")[0]
            gf = entry["forward_gflops"]["model" if base == "model" else base]
            ratio = entry.get("ratio_to_model_eager", {}).get(name, "")
            pct = "" if s["fraction_of_fp32_peak"] is None else f"{100 * s['fraction_of_fp32_peak']:.1f}"
            lines.append(f"| {name} | {shape} | {s['median_ms']:.2f} | {s['p90_ms']:.2f} | "
                         f"{s['scenes_per_s']:.0f} | {gf:.3f} | {s['gflops_per_s']:.1f} | {pct} | "
                         f"{ratio} |")
    compiles = {bs: e["compile_s"] for bs, e in report["batches"].items() if "compile_s" in e}
    if compiles:
        shown = ", ".join(f"batch {bs}: {t:.1f} s" for bs, t in compiles.items())
        bf16 = {bs: e["compile_bf16_s"] for bs, e in report["batches"].items()
                if "compile_bf16_s" in e}
        if bf16:
            shown += " (bf16: " + ", ".join(f"{t:.1f} s" for t in bf16.values()) + ")"
        lines.append(f"compile time (first call per shape, not in the latencies): {shown}; "
                     f"inductor options {report['backend'].get('inductor_options')}")
    params = ", ".join(f"{k} {v:,}" for k, v in report["parameters"].items())
    lines.append(f"parameters: {params}; peak RSS {report['peak_rss_mb']} MB")
    if "bf16" in report:
        lines.append(f"bf16 autocast: {json.dumps(report['bf16'])}")
    if "train" in report:
        t = report["train"]["model"]
        lines.append(f"train (forward+backward): {t['median_ms']:.1f} ms median, "
                     f"{t['scenes_per_s']:.0f} scenes/s")
    if "sweep" in report:
        pts = ", ".join(f"{r['agents']}: {r['median_ms']:.2f}" for r in report["sweep"]["rows"])
        lines.append(f"agent sweep (batch 1, median ms): {pts} -> {report['sweep']['plot']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI
VARIANTS: dict[str, dict] = {
    "dense": dict(temporal_attention="dense", spatial_attention="dense"),
    "sparse": dict(temporal_attention="sparse", spatial_attention="sparse"),
    "weighted": dict(temporal_attention="weighted", spatial_attention="weighted"),
    "selective": dict(temporal_attention="selective", spatial_attention="selective"),
}


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None, "null": None}.get(text.lower(), text)


def parse_overrides(items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--net {item!r}: expected key=value, e.g. temporal_attention=dense")
        out[key.strip()] = _value(value.strip())
    return out


def add_model_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--net", nargs="*", default=[], metavar="KEY=VALUE",
                        help="MFPNet keyword overrides, e.g. temporal_attention=dense")
    parser.add_argument("--experiment", choices=sorted(VARIANTS), default=None,
                        help="an attention variant (both temporal and spatial)")
    parser.add_argument("--ckpt", default=None, help="a Lightning checkpoint or state_dict")
    parser.add_argument("--source", default="synthetic",
                        help="synthetic, argoverse (with --root) or a cache directory")
    parser.add_argument("--root", default=None, help="data root for --source argoverse")
    parser.add_argument("--split", default="val")
    parser.add_argument("--split-file", default=None,
                        help="argoverse: JSON {split: [ids]} for a flat folder or archive")
    parser.add_argument("--extract-dir", default=None, help="argoverse: where an archive unpacks")
    parser.add_argument("--num-scenes", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0)


def build_net(args: argparse.Namespace, extra: Mapping | None = None) -> nn.Module:
    from mfp.model import MFPNet

    kwargs = {**VARIANTS.get(args.experiment or "", {}), **parse_overrides(args.net),
              **dict(extra or {})}
    net = MFPNet(**kwargs)
    if args.ckpt:
        from mfp.callbacks import load_checkpoint  # weights_only=True: no pickled code runs

        state = load_checkpoint(args.ckpt)
        state = state.get("state_dict", state)
        prefix = "net."
        if any(k.startswith(prefix) for k in state):
            state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        net.load_state_dict(state)
    return net.eval()


def source_kwargs(args: argparse.Namespace) -> dict:
    """Reader options of the CLI (only those given)."""
    return {k: v for k, v in (("split_file", args.split_file), ("extract_dir", args.extract_dir))
            if v is not None}


def _int_list(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m mfp.bench",
                                     description=__doc__.splitlines()[0])
    add_model_args(parser)
    parser.add_argument("--compare", default="",
                        help="variants timed side by side with the model, e.g. dense,sparse,weighted")
    parser.add_argument("--backend", default=DEFAULTS["backend"],
                        choices=["eager", "compile", "onnxruntime"])
    parser.add_argument("--threads", type=int, default=DEFAULTS["threads"])
    parser.add_argument("--warmup", type=int, default=DEFAULTS["warmup"])
    parser.add_argument("--iters", type=int, default=DEFAULTS["iters"])
    parser.add_argument("--batch-sizes", type=_int_list, default=DEFAULTS["batch_sizes"])
    parser.add_argument("--agents", type=lambda s: None if s.lower() in ("none", "null") else int(s),
                        default=DEFAULTS["agents"], help="agents per scene (null: as they come)")
    parser.add_argument("--sweep-agents", type=_int_list, default=[],
                        help="e.g. 10,25,50,100,200,300")
    parser.add_argument("--train", action="store_true")
    parser.add_argument("--bf16", action="store_true")
    parser.add_argument("--onnx-path", default=None)
    parser.add_argument("--out", default="outputs/bench")
    parser.add_argument("--default-malloc", action="store_true",
                        help="leave glibc malloc untuned (mfp.runtime.tune_malloc)")
    args = parser.parse_args(argv)
    if not args.default_malloc:
        tune_malloc()
    torch.manual_seed(args.seed)
    net = build_net(args)
    others = {}
    for name in filter(None, args.compare.split(",")):
        if name not in VARIANTS:
            raise SystemExit(f"--compare {name!r}: choose from {sorted(VARIANTS)}")
        torch.manual_seed(args.seed)
        others[name] = build_net(argparse.Namespace(**{**vars(args), "experiment": name,
                                                       "ckpt": None}))
    scenes = load_scenes(args.source, args.num_scenes, root=args.root, split=args.split,
                         **source_kwargs(args))
    cfg = {"backend": args.backend, "threads": args.threads, "warmup": args.warmup,
           "iters": args.iters, "batch_sizes": args.batch_sizes, "agents": args.agents,
           "sweep_agents": args.sweep_agents, "train": args.train, "bf16": args.bf16,
           "onnx_path": args.onnx_path}
    return run_bench(net, scenes, cfg, args.out, others=others)


if __name__ == "__main__":
    main()
