"""The timing loop: every forward timed on its own, round-robin over the models compared.

Each call is timed with `time.perf_counter` under `torch.inference_mode()`. Several runners
share one loop: iteration i runs every runner once, in an order rotated by i, so load on a
shared machine hits every model alike and their ratios are side by side. Reported: median,
p90 and min latency, and scenes/s = batch size / median.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Mapping

import torch

from mfp.data.batch import SceneBatch

# a forward on one backend: SceneBatch -> {"traj", "vel", "logits"} (torch tensors)
Runner = Callable[[SceneBatch], dict]


def latency_stats(times_s: list[float], batch_size: int) -> dict:
    """Median / p90 / min in ms and scenes per second of a list of per-call times (seconds)."""
    times_ms = sorted(t * 1e3 for t in times_s)
    median = statistics.median(times_ms)
    p90 = times_ms[min(len(times_ms) - 1, math.ceil(0.9 * len(times_ms)) - 1)]
    return {"median_ms": round(median, 3), "p90_ms": round(p90, 3),
            "min_ms": round(times_ms[0], 3), "scenes_per_s": round(batch_size * 1e3 / median, 1),
            "iters": len(times_ms)}


def time_runners(runners: Mapping[str, Runner], batch: SceneBatch, warmup: int,
                 iters: int) -> dict[str, dict]:
    """`warmup` untimed calls of each runner, then `iters` timed rounds over all of them."""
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
    return {n: latency_stats(times[n], batch.batch_size) for n in names}
