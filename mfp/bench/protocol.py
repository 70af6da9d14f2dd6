"""`run_bench`: the latency protocol of `task=bench` (the steps: see mfp/bench/__init__.py)."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mfp.bench.backends import eager_runner, error_text, first_calls, make_runner
from mfp.bench.hardware import cpu_info, peak_rss_mb
from mfp.bench.probes import bf16_effect, forward_flops, operator_calls, train_throughput
from mfp.bench.report import format_table, plot_sweep
from mfp.bench.scenes import grown_scene, make_batch, scenes_with_agents
from mfp.bench.timing import Runner, time_runners
from mfp.data.batch import Scene, SceneBatch, collate_scenes
from mfp.runtime import malloc_state

# the keys of the `bench` config group that the protocol reads (conf/bench/default.yaml)
KEYS = ("backend", "threads", "warmup", "iters", "rounds", "batch_sizes", "agents", "sweep_agents",
        "sweep_iters", "train", "train_batch", "train_iters", "train_dt", "bf16", "onnx_path",
        "aoti_path", "compile_mode", "compile_freezing", "compile_cpp_wrapper", "onnx_spinning")


def check_config(cfg: Mapping) -> None:
    """A clear error for a bench config that is not the composed `bench` group."""
    missing = [k for k in KEYS if k not in cfg]
    if missing:
        raise ValueError(f"bench config lacks {missing}: pass the `bench` group as Hydra composes "
                         "it from conf/bench/default.yaml (mfp.build.compose_config(...).bench)")
    if cfg["train"] and cfg["train_dt"] is None:
        raise ValueError("bench.train=true needs bench.train_dt (seconds per future step); "
                         "task=bench fills in the data set's step when it is null")


def _runners(net: nn.Module, others: Mapping[str, nn.Module], cfg: Mapping, pool: list[Scene],
             out_dir: Path, backend_info: dict) -> dict[str, Runner]:
    """Every runner timed side by side; a backend that cannot start is reported in
    `backend_info` and left out, and eager always runs."""
    backend = backend_info["name"]
    runners: dict[str, Runner] = {}
    try:
        primary, facts = make_runner(net, backend, cfg, pool, out_dir)
        backend_info.update(facts)
        runners[f"model[{backend}]"] = primary
    except Exception as err:  # noqa: BLE001 - reported; eager still runs
        backend_info["error"] = error_text(err)
    if backend != "eager":
        runners["model[eager]"] = eager_runner(net)
    if cfg["bf16"]:
        runners["model[eager-bf16]"] = eager_runner(net, bf16=True)
        if "model[compile]" in runners:
            # a graph of its own: inductor fuses the casts into the neighbouring kernels, the
            # cost that makes eager autocast slower than fp32 on small tensors
            runners["model[compile-bf16]"], _ = make_runner(net, "compile", cfg, pool, out_dir,
                                                            bf16=True)
    for name, model in others.items():
        runners[f"{name}[eager]"] = eager_runner(model)
    return runners


def _time_batch(runners: dict[str, Runner], batch: SceneBatch, cfg: Mapping,
                backend_info: dict) -> dict:
    """Timings of every runner on `batch`; a primary backend that fails here is reported,
    dropped, and the others timed again without it."""
    backend = backend_info["name"]
    entry: dict = {"shape": list(batch.hist.shape[:2])}
    warmup, iters, rounds = int(cfg["warmup"]), int(cfg["iters"]), int(cfg["rounds"])
    try:
        if backend == "compile":  # compile time is not latency: report it apart
            first_calls(runners, batch, entry, backend_info)
        entry["timings"] = time_runners(runners, batch, warmup, iters, rounds)
    except Exception as err:
        if backend == "eager" or f"model[{backend}]" not in runners:
            raise
        backend_info["error"] = error_text(err)
        runners.pop(f"model[{backend}]")
        entry["timings"] = time_runners(runners, batch, warmup, iters, rounds)
    return entry


def _add_work(entry: dict, batch: SceneBatch, nets: Mapping[str, nn.Module],
              runners: Mapping[str, Runner], fp32_peak: float) -> None:
    """FLOPs per model, achieved GFLOP/s and % of peak per runner, operator calls per eager
    runner, and each runner's latency relative to model[eager]."""
    flops = {k: forward_flops(m, batch) for k, m in nets.items()}
    entry["forward_gflops"] = {k: round(v / 1e9, 4) for k, v in flops.items()}
    entry["operator_calls"] = {name: operator_calls(runners[name], batch)
                               for name in entry["timings"] if "[eager" in name}
    for name, stats in entry["timings"].items():
        stats["gflops_per_s"] = round(flops[name.split("[")[0]] / stats["median_ms"] / 1e6, 2)
        stats["fraction_of_fp32_peak"] = (round(stats["gflops_per_s"] / fp32_peak, 4)
                                          if fp32_peak else None)
    ref = entry["timings"].get("model[eager]", {}).get("median_ms")
    if ref:
        entry["ratio_to_model_eager"] = {k: round(v["median_ms"] / ref, 3)
                                         for k, v in entry["timings"].items()}


def power_law(agents: Sequence[int], ms: Sequence[float]) -> dict:
    """Least-squares fit of `ms = scale_ms * agents ** exponent` in log-log space."""
    exponent, log_scale = np.polyfit(np.log(agents), np.log(ms), 1)
    return {"exponent": round(float(exponent), 3), "scale_ms": round(float(np.exp(log_scale)), 4)}


def agent_sweep(runners: Mapping[str, Runner], scenes: Sequence[Scene], counts: Sequence[int],
                iters: int, warmup: int, rounds: int, out_dir: Path) -> dict:
    """Batch-1 latency of one scene grown (or cut) to each agent count, every runner timed side
    by side; the peak RSS after each count; per runner a power-law fit over the counts (with
    at least two of them); and the plot."""
    rows = []
    for n in counts:
        batch = collate_scenes([grown_scene(scenes, int(n))])
        rows.append({"agents": int(n), "timings": time_runners(runners, batch, warmup, iters, rounds),
                     "peak_rss_mb": round(peak_rss_mb(), 1)})
    fit = {}
    if len({r["agents"] for r in rows}) >= 2:
        fit = {name: power_law([r["agents"] for r in rows],
                               [r["timings"][name]["median_ms"] for r in rows]) for name in runners}
    return {"rows": rows, "fit": fit, "plot": str(plot_sweep(rows, fit, out_dir / "sweep.png"))}


def run_bench(net: nn.Module, scenes, cfg: Mapping, out_dir: str | Path,
              others: Mapping[str, nn.Module] | None = None, meta: Mapping | None = None) -> dict:
    """Run the protocol; returns (and writes) the bench.json dict and prints its table.

    Args:
        net: the model (random or trained weights); forward(SceneBatch) -> dict.
        scenes: real scenes (a list, or a dataset whose items are `Scene`s).
        cfg: the `bench` config group as composed by Hydra, as a plain dict (every key of
            conf/bench/default.yaml; no defaults here).
        out_dir: where bench.json (and sweep.png, model.onnx) go.
        others: more models (variants, baselines) timed eager in the same loop as `net`.
        meta: extra top-level keys of bench.json (task=bench: the checkpoint and experiment).
    """
    check_config(cfg)
    # the bench's thread count is its own: a caller (a notebook, a test session) gets its own
    # back, or every later forward in that process would run at the bench's count
    previous = torch.get_num_threads()
    torch.set_num_threads(int(cfg["threads"]))
    try:
        return _run(net, scenes, cfg, Path(out_dir), others, meta)
    finally:
        torch.set_num_threads(previous)


def _run(net: nn.Module, scenes, cfg: Mapping, out_dir: Path,
         others: Mapping[str, nn.Module] | None, meta: Mapping | None) -> dict:
    """`run_bench` at the bench's thread count."""
    out_dir.mkdir(parents=True, exist_ok=True)
    scenes = scenes if isinstance(scenes, list) else list(scenes)
    pool = scenes_with_agents(scenes, cfg["agents"])
    others = {k: m.eval() for k, m in (others or {}).items()}
    nets = {"model": net.eval(), **others}
    backend_info: dict = {"name": str(cfg["backend"])}
    report: dict = {
        **dict(meta or {}),
        "config": dict(cfg),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "malloc": malloc_state(),
        "cpu": cpu_info(),
        "load_avg_start": list(os.getloadavg()),
        "scenes": {"given": len(scenes), "used": len(pool),
                   "mean_agents": round(float(np.mean([s.num_agents for s in pool])), 2)},
        "parameters": {k: sum(p.numel() for p in m.parameters()) for k, m in nets.items()},
        "backend": backend_info,
    }
    runners = _runners(net, others, cfg, pool, out_dir, backend_info)
    report["batches"] = {}
    for bs in cfg["batch_sizes"]:
        batch = make_batch(pool, int(bs))
        entry = _time_batch(runners, batch, cfg, backend_info)
        _add_work(entry, batch, nets, runners, report["cpu"]["fp32_peak_gflops"])
        entry["peak_rss_mb"] = round(peak_rss_mb(), 1)
        report["batches"][str(bs)] = entry

    if cfg["bf16"]:
        report["bf16"] = bf16_effect(net, pool)
    if cfg["sweep_agents"]:
        # eager beside the backend; compile (static shapes) would recompile for every count
        backend = backend_info["name"]
        sweep_runners = {"model[eager]": runners.get("model[eager]") or eager_runner(net)}
        if backend != "compile" and f"model[{backend}]" in runners:
            sweep_runners[f"model[{backend}]"] = runners[f"model[{backend}]"]
        report["sweep"] = agent_sweep(sweep_runners, scenes, cfg["sweep_agents"],
                                      int(cfg["sweep_iters"]), max(2, int(cfg["warmup"]) // 2),
                                      int(cfg["rounds"]), out_dir)
    if cfg["train"]:
        report["train"] = {"model": train_throughput(
            net, make_batch(pool, int(cfg["train_batch"])), int(cfg["train_iters"]),
            float(cfg["train_dt"]))}
    report["peak_rss_mb"] = round(peak_rss_mb(), 1)
    report["load_avg_end"] = list(os.getloadavg())
    (out_dir / "bench.json").write_text(json.dumps(report, indent=2))
    print(format_table(report))
    return report
