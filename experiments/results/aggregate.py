"""Jobs -> table rows: blocks per data setting, one run per seed, mean ± sample std.

- A block is one data setting: (source, metric convention, K). Runs on different data never
  share a row.
- Rows are keyed by `run_name` (conf/experiment/*.yaml sets one per table row).
- Two runs of one row with the same seed count once (a finished one over a failed one, then the
  latest finished), so a rerun or a resumed job does not weigh double.
- Our numbers are mean ± sample std (ddof = 1) over the finished seeds that logged the metric.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from .collect import EVALUATED_TASKS, Job, display_path

DASH = "—"
DataKey = tuple  # (source, convention, ks)
Blocks = dict[DataKey, dict[str, list[Job]]]  # {data key: {run_name: [jobs, one per seed]}}


def data_key(run: Job) -> DataKey:
    d = run["data"]
    return (d.get("source") or "unknown", d.get("convention") or "unknown", tuple(d.get("ks") or ()))


def in_corruption_study(run: Job) -> bool:
    """Evaluated under corrupted histories, or tagged as part of the corruption study."""
    c = run.get("corruption") or {}
    return bool(c.get("outlier_rate") or c.get("noise_std")) or "corruption_study" in run["tags"]


def group_runs(runs: list[Job]) -> Blocks:
    """{data key: {run_name: [runs]}} over evaluated tasks, one run per seed; the corruption
    study's runs are left to its own table."""
    blocks: dict = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if r["task"] is not None and r["task"] not in EVALUATED_TASKS:
            continue
        if in_corruption_study(r):  # corrupted inputs: only the corruption table shows them
            continue
        blocks[data_key(r)][r["run_name"]].append(r)
    return {key: {name: dedupe(rs) for name, rs in blocks[key].items()}
            for key in sorted(blocks, key=block_order)}


def block_order(key: DataKey) -> tuple:
    """Synthetic blocks first, then by convention, source and K."""
    source, convention, ks = key
    return (source != "synthetic", convention, source, ks)


def dedupe(runs: list[Job]) -> list[Job]:
    """One run per seed: a finished one over a failed one, then the latest finished. Unseeded
    runs all count, after the seeded ones."""
    by_seed: dict[Any, Job] = {}
    unseeded = []
    for r in runs:
        if r["seed"] is None:
            unseeded.append(r)
            continue
        best = by_seed.get(r["seed"])
        if best is None or _rank(r) > _rank(best):
            by_seed[r["seed"]] = r
    return sorted(by_seed.values(), key=lambda r: (r["seed"], r["dir"])) + unseeded


def _rank(r: Job) -> tuple:
    return (r["status"] == "ok", r["finished"] or 0.0, r["dir"])


def kept_dirs(runs: list[Job]) -> set[str]:
    """The job directories that count in the tables (one per row and seed)."""
    return {r["dir"] for rows in group_runs(runs).values() for rs in rows.values() for r in rs}


def block_timing(rows: dict[str, list[Job]]) -> dict | None:
    """The block's {dt, t_hist, t_fut}, from the first run that recorded it."""
    for rs in rows.values():
        for r in rs:
            if r["data"].get("timing"):
                return r["data"]["timing"]
    return None


def main_k(key: DataKey) -> int | None:
    """The block's largest K: the one single-K tables report."""
    return max(key[2]) if key[2] else None


# ----------------------------------------------------------------------------- mean ± std
def aggregate(runs: list[Job], stage: str, metric: str) -> dict:
    """{'mean', 'std', 'n'} of `<stage>/<metric>` over the finished runs that logged a finite
    value; std is None for a single run."""
    vals = []
    for r in runs:
        if r["status"] != "ok":
            continue
        v = r.get(stage, {}).get(f"{stage}/{metric}")
        if isinstance(v, (int, float)) and math.isfinite(v):
            vals.append(float(v))
    if not vals:
        return {"mean": None, "std": None, "n": 0}
    arr = np.asarray(vals, dtype=np.float64)
    std = float(arr.std(ddof=1)) if arr.size > 1 else None
    return {"mean": float(arr.mean()), "std": std, "n": int(arr.size)}


def n_finished(runs: list[Job]) -> int:
    return sum(r["status"] == "ok" for r in runs)


# ----------------------------------------------------------------------------- cells
STAT_NOTE = ("Ours: mean ± sample std over seeds (Runs = number of finished runs); (n=k) marks a "
             "metric only k runs logged; — = not reported / not run.")


def fmt_agg(agg: dict, n_ok: int, digits: int) -> str:
    """'1.234 ± 0.056', with '(n=k)' when fewer than the row's `n_ok` finished runs logged it."""
    if agg["mean"] is None:
        return DASH
    s = f"{agg['mean']:.{digits}f}"
    if agg["std"] is not None:
        s += f" ± {agg['std']:.{digits}f}"
    if agg["n"] < n_ok:
        s += f" (n={agg['n']})"
    return s


def fmt_paper(v) -> str:
    """A number of the paper's tables as printed there (two decimals), ✓ for a flag."""
    if v is None:
        return DASH
    if isinstance(v, bool):
        return "✓" if v else ""
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def runs_cell(runs: list[Job]) -> str:
    """'3', or '2; 1 failed (see DIR/train.log)', or 'failed (see DIR/train.log)', or '—'."""
    ok = [r for r in runs if r["status"] == "ok"]
    bad = [r for r in runs if r["status"] != "ok"]
    if not runs:
        return DASH
    if not bad:
        return str(len(ok))
    see = display_path(Path(bad[0]["log"]))
    more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
    if not ok:
        return f"failed (see {see}{more})"
    return f"{len(ok)}; {len(bad)} failed (see {see}{more})"


def metric_cells(runs: list[Job], stage: str, metrics: list[str], digits: int) -> list[str]:
    """One cell per metric; 'failed' throughout for a row whose every run failed."""
    n_ok = n_finished(runs)
    if runs and n_ok == 0:
        return ["failed"] * len(metrics)
    return [fmt_agg(aggregate(runs, stage, m), n_ok, digits) for m in metrics]


def seeds_of(runs: list[Job]) -> str:
    """The finished runs' seeds: '1,2,3'."""
    return ",".join(str(r["seed"]) for r in runs if r["status"] == "ok" and r["seed"] is not None)
