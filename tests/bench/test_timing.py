"""The timing loop's schedule (mfp/bench/timing.py): who is called when, not how fast."""

from __future__ import annotations

import itertools

import pytest

from mfp.bench import timing
from mfp.bench.scenes import make_batch


def _recording(log: list[str], names: list[str]) -> dict:
    return {n: (lambda batch, n=n: log.append(n)) for n in names}


@pytest.fixture
def batch(scenes):
    return make_batch(scenes, 2)


def _runs(log: list[str]) -> list[tuple[str, int]]:
    """The call log as (runner, consecutive calls) pairs."""
    return [(n, len(list(g))) for n, g in itertools.groupby(log)]


def test_each_round_is_a_run_of_one_runner_after_its_rewarm(batch):
    log: list[str] = []
    stats = timing.time_runners(_recording(log, ["a", "b"]), batch, warmup=1, iters=10, rounds=3)
    assert all(s["iters"] == 10 for s in stats.values())
    assert all(s["scenes_per_s"] > 0 for s in stats.values())
    timed = _runs(log[2:])  # after the warm-up calls a, b
    # rounds of 4, 3, 3 timed calls, each after REWARM untimed ones; the order rotates per round
    r = timing.REWARM
    assert timed == [("a", r + 4), ("b", (r + 4) + (r + 3)), ("a", (r + 3) + (r + 3)), ("b", r + 3)]


def test_rounds_clamp_to_the_timed_calls_and_one_runner_needs_no_rewarm(batch):
    log: list[str] = []
    stats = timing.time_runners(_recording(log, ["only"]), batch, warmup=2, iters=3, rounds=50)
    assert stats["only"]["iters"] == 3 and len(log) == 2 + 3
    log.clear()
    timing.time_runners(_recording(log, ["a", "b"]), batch, warmup=0, iters=2, rounds=0)
    assert _runs(log) == [("a", timing.REWARM + 2), ("b", timing.REWARM + 2)]


def test_rounds_equal_to_iters_alternate_single_calls(batch):
    log: list[str] = []
    timing.time_runners(_recording(log, ["a", "b"]), batch, warmup=0, iters=4, rounds=4)
    per_round = timing.REWARM + 1
    assert _runs(log) == [("a", per_round), ("b", 2 * per_round), ("a", 2 * per_round),
                          ("b", 2 * per_round), ("a", per_round)]
