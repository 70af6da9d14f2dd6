"""The bench report for people: a Markdown table of bench.json, and the agent-sweep plot."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path


def _model_of(runner_name: str) -> str:
    """`dense[eager]` -> `dense`: the key of the per-model entries (FLOPs, parameters)."""
    return runner_name.split("[")[0]


def _row(name: str, shape: str, s: dict, entry: dict) -> str:
    gflop = entry["forward_gflops"][_model_of(name)]
    ops = entry.get("operator_calls", {}).get(name, {}).get("top_level", "")
    ratio = entry.get("ratio_to_model_eager", {}).get(name, "")
    pct = "" if s["fraction_of_fp32_peak"] is None else f"{100 * s['fraction_of_fp32_peak']:.1f}"
    return (f"| {name} | {shape} | {s['median_ms']:.2f} | {s['p90_ms']:.2f} | "
            f"{s['scenes_per_s']:.0f} | {gflop:.3f} | {ops} | {s['gflops_per_s']:.1f} | {pct} | "
            f"{ratio} |")


def _compile_line(report: dict) -> str | None:
    backend = report["backend"]
    if "compile_s" in backend:  # aoti: one ahead-of-time compile for every shape
        return (f"{backend['name']} compile time (once, not in the latencies): "
                f"{backend['compile_s']:.1f} s; inductor options {backend['inductor_options']}")
    batches = report["batches"]
    compiles = {bs: e["compile_s"] for bs, e in batches.items() if "compile_s" in e}
    if not compiles:
        return None
    shown = ", ".join(f"batch {bs}: {t:.1f} s" for bs, t in compiles.items())
    bf16 = [e["compile_bf16_s"] for e in batches.values() if "compile_bf16_s" in e]
    if bf16:
        shown += " (bf16: " + ", ".join(f"{t:.1f} s" for t in bf16) + ")"
    return (f"compile time (first call per shape, not in the latencies): {shown}; "
            f"inductor options {report['backend'].get('inductor_options')}")


def format_table(report: dict) -> str:
    """bench.json as a header line, one table row per runner and batch size, and the extras
    (compile times, parameters, bf16, training, sweep) below. `ops`: operators dispatched per
    forward from Python (eager runners; a compiled graph or a session dispatches its own)."""
    cpu = report["cpu"]
    lines = [f"# {cpu['model']}, {report['threads']} threads, torch {report['torch']}, "
             f"fp32 peak {cpu['fp32_peak_gflops']} GFLOP/s ({cpu['peak_assumption']}); "
             f"load avg {report['load_avg_start'][0]:.2f} -> {report['load_avg_end'][0]:.2f}"]
    if "error" in report["backend"]:
        lines.append(f"# backend {report['backend']['name']} FAILED: {report['backend']['error']}")
    lines.append("| model [backend] | batch x agents | median ms | p90 ms | scenes/s | GFLOP "
                 "| ops | GFLOP/s | % peak | x model[eager] |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for entry in report["batches"].values():
        shape = "x".join(map(str, entry["shape"]))
        lines.extend(_row(name, shape, s, entry) for name, s in entry["timings"].items())
    if (compiled := _compile_line(report)) is not None:
        lines.append(compiled)
    params = ", ".join(f"{k} {v:,}" for k, v in report["parameters"].items())
    lines.append(f"parameters: {params}; peak RSS {report['peak_rss_mb']} MB")
    if "bf16" in report:
        lines.append(f"bf16 autocast: {json.dumps(report['bf16'])}")
    if "train" in report:
        t = report["train"]["model"]
        lines.append(f"train (forward+backward): {t['median_ms']:.1f} ms median, "
                     f"{t['scenes_per_s']:.0f} scenes/s")
    if "sweep" in report:
        sweep = report["sweep"]
        for name in sweep["rows"][0]["timings"]:
            pts = ", ".join(f"{r['agents']}: {r['timings'][name]['median_ms']:.2f}"
                            for r in sweep["rows"])
            fit = sweep["fit"].get(name)
            law = f"; ~ agents^{fit['exponent']:.2f}" if fit else ""
            lines.append(f"agent sweep {name} (batch 1, median ms): {pts}{law}")
        lines.append(f"agent sweep: peak RSS {sweep['rows'][-1]['peak_rss_mb']} MB after "
                     f"{sweep['rows'][-1]['agents']} agents -> {sweep['plot']}")
    return "\n".join(lines)


def plot_sweep(rows: Sequence[dict], fit: dict, path: Path) -> Path:
    """Batch-1 median latency of every runner against agents per scene, log-log, with each
    runner's fitted power law, as a PNG."""
    import matplotlib  # heavy, and only the sweep plots

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    xs = [r["agents"] for r in rows]
    for name in rows[0]["timings"]:
        line, = ax.plot(xs, [r["timings"][name]["median_ms"] for r in rows], "o-", label=name)
        if name in fit:
            law = fit[name]
            ax.plot(xs, [law["scale_ms"] * x ** law["exponent"] for x in xs], ":",
                    color=line.get_color(), label=f"~ agents^{law['exponent']:.2f}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("agents per scene")
    ax.set_ylabel("median latency, one scene (ms)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
