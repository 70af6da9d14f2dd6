"""The timing loop: every forward timed on its own, in alternating rounds over the models compared.

Each call is timed with `time.perf_counter` under `torch.inference_mode()`. Several runners
share one loop of `rounds` rounds: in each round every runner, in an order rotated by the
round, makes `REWARM` untimed calls and then its share of the timed calls in a row. Load on a
shared machine therefore hits every model alike and their ratios stay side by side, while each
timed call follows a call of the same model, as it does in deployment (caches and the thread
pool hold that model's state). `rounds=iters` alternates single calls instead. Reported:
median, p90 and min latency, and scenes/s = batch size / median.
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


REWARM = 2  # untimed calls of a runner at the start of each of its rounds


def time_runners(runners: Mapping[str, Runner], batch: SceneBatch, warmup: int,
                 iters: int, rounds: int = 5) -> dict[str, dict]:
    """`warmup` untimed calls of each runner, then `iters` timed calls of each in `rounds`
    alternating rounds (module docstring); `rounds` is clamped to 1..iters."""
    names = list(runners)
    rounds = max(1, min(int(rounds), int(iters)))
    rewarm = REWARM if len(names) > 1 else 0  # a runner alone keeps its state between rounds
    times: dict[str, list[float]] = {n: [] for n in names}
    with torch.inference_mode():
        for _ in range(warmup):
            for n in names:
                runners[n](batch)
        for r in range(rounds):
            share = iters // rounds + (r < iters % rounds)  # the calls of this round
            for j in range(len(names)):
                n = names[(r + j) % len(names)]
                run = runners[n]
                for _ in range(rewarm):
                    run(batch)
                for _ in range(share):
                    t0 = time.perf_counter()
                    run(batch)
                    times[n].append(time.perf_counter() - t0)
    return {n: latency_stats(times[n], batch.batch_size) for n in names}
