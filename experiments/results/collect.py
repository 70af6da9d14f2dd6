"""Crawl run directories and read each job into a `Job`: what the tables need, nothing else.

A job directory is a folder holding `metrics.json` or `.hydra/config.yaml` (what `python -m
mfp.run` leaves per run, and per job of a multirun). `metrics.json` is read only through
`mfp.record.RunRecord`, the schema its writer uses; the job's composed config fills what the
record does not say (a job killed before writing it, files of older versions) and the budget
columns (max epochs, train scenes), which only the config knows.

A job that raised or was killed is a `status: failed` Job with the reason and its log, never
dropped: its row says so in every table.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, TypedDict

import yaml

from mfp.record import RunRecord

EVALUATED_TASKS = ("train", "eval")  # tasks whose metrics.json carries val/test metrics
SKIP_DIRS = {".hydra", "checkpoints", "csv", "tensorboard", "wandb", "plots", "__pycache__"}
NO_TASK = "unknown"  # RunRecord.from_dict's task of a record that names none


class JobData(TypedDict):
    """The data a job ran on: the key of its table block (with `ks`)."""

    source: str | None        # synthetic, argoverse, av1_real, ethucy_<fold>, ...
    convention: str | None    # metric convention: argoverse | nuscenes
    ks: list[int]             # the K of minADE_K / minFDE_K / MR_K
    timing: dict | None       # {dt, t_hist, t_fut}


class BenchSummary(TypedDict):
    """The parts of a bench.json the latency table (Table 3) uses."""

    cpu: str | None
    threads: int | None
    torch: str | None
    backend: str | None
    checkpoint: str | None        # the timed weights
    mean_agents: float | None
    load_avg: float | None
    latency_ms: dict[str, dict[str, float]]  # {runner: {batch size: median ms}}
    main_runner: str              # `model[<backend>]`
    iters: int | None             # timed forwards per batch size (bench.iters)
    rounds: int | None            # alternating rounds they ran in (bench.rounds; None: single calls)
    ops: int | None               # operators model[eager] dispatches per batch-1 forward
    peak_fraction: dict[str, float]  # {runner: fraction of the fp32 peak at the largest batch}
    largest_batch: int | None     # that batch size (None: no batch sizes)
    warmup: int | None            # untimed forwards before them (bench.warmup)
    peers: dict[str, dict]        # {`peer_<name>`: {"latency_ms": {batch: ms}, "ops": n,
                                  #   "peak_fraction": f}}: peers timed beside the model


class Job(TypedDict):
    """One job directory, as the tables and the RESULTS section read it."""

    dir: str
    log: str                      # <task>.log, where a failed job's traceback is
    status: str                   # ok | failed
    reason: str | None            # why a job is failed
    task: str | None
    run_name: str                 # the table row
    seed: int | None
    tags: list[str]
    data: JobData
    val: dict[str, float]         # {"val/minFDE_6": ...}
    test: dict[str, float]
    parameters: int | None
    epochs: int | None            # epochs completed
    max_epochs: int | None        # from the config
    train_scenes: int | None      # the synthetic source's train split size, from the config
    limit_train_batches: Any
    git_revision: str | None
    wall_time_s: float | None
    finished: float | None        # metrics.json's mtime
    overrides: list[str]          # .hydra/overrides.yaml
    corruption: dict[str, float]  # {outlier_rate, noise_std} of eval.corruption
    bench: BenchSummary | None    # task=bench only
    plots: list[str]
    learning_curves: str | None


def collect_runs(paths) -> list[Job]:
    """Every job directory under `paths` as a `Job`, sorted by directory.

    Raises FileNotFoundError for a path that does not exist (a typo should not print empty
    tables). Directories are walked recursively; a job directory is not descended into. A path
    to a file stands for its folder (`.../metrics.json` is its job).
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    jobs: dict[Path, None] = {}
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise FileNotFoundError(f"{p} does not exist (expected a run or multirun directory)")
        if p.is_file():
            p = p.parent
        for d in _job_dirs(p):
            jobs[d.resolve()] = None
    return [read_job(d) for d in sorted(jobs)]


def _is_job_dir(d: Path) -> bool:
    return (d / "metrics.json").is_file() or (d / ".hydra" / "config.yaml").is_file()


def _job_dirs(root: Path):
    if _is_job_dir(root):
        yield root
        return
    for dirpath, dirnames, _ in os.walk(root):
        here = Path(dirpath)
        keep = []
        for name in sorted(dirnames):
            if name in SKIP_DIRS or name.startswith("."):
                continue
            sub = here / name
            if _is_job_dir(sub):
                yield sub
            else:
                keep.append(name)
        dirnames[:] = keep


def _load_yaml(path: Path):
    try:
        return yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return None


def _get(d: Any, *keys, default=None):
    """`d[k1][k2]...`, or `default` where a level is missing or not a mapping."""
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def _source_name(cfg: dict | None) -> str | None:
    """`mfp.data.sources.synthetic.SyntheticSource` -> `synthetic` (for jobs without metrics)."""
    target = _get(cfg, "data", "source", "_target_")
    if not isinstance(target, str):
        return None
    parts = target.split(".")
    return parts[-2] if len(parts) >= 2 else target


def _log_file(d: Path, task: str | None) -> Path:
    """The job's log (conf/hydra/default.yaml: `<run dir>/<task>.log`), or the job dir itself."""
    if task and (d / f"{task}.log").is_file():
        return d / f"{task}.log"
    logs = sorted(d.glob("*.log"))
    if logs:
        return logs[0]
    return d / f"{task}.log" if task else d


def display_path(p: Path) -> str:
    """`p` relative to the working directory, as the tables print job directories."""
    try:
        return os.path.relpath(p)
    except ValueError:  # another drive on Windows
        return str(p)


def _read_record(path: Path) -> tuple[RunRecord | None, str | None]:
    """The job's run record, or None and why there is none."""
    if not path.is_file():
        return None, "no metrics.json (the job raised, was killed, or is still running)"
    try:
        return RunRecord.read(path), None
    except OSError as err:
        return None, f"unreadable metrics.json ({err.__class__.__name__})"
    except (ValueError, TypeError) as err:
        # RunRecord.read's errors name the file (the job's directory is printed beside the
        # reason, so it says `metrics.json`) and the likely cause
        text = str(err)
        if str(path) in text:
            return None, text.replace(str(path), "metrics.json")
        return None, f"unreadable metrics.json ({err.__class__.__name__}: {text})"


def _first_line(text: str, limit: int = 200) -> str:
    """The first line of an error message, cut to `limit` characters (the log has the rest)."""
    line = text.strip().splitlines()[0] if text.strip() else ""
    return line if len(line) <= limit else line[:limit - 3] + "..."


def _task_name(task: Any) -> str | None:
    # an enum-valued task may have been written as `Task.train`
    return str(task).rsplit(".", 1)[-1] if task is not None else None


def read_job(d: Path) -> Job:
    """One job directory -> a `Job`: the run record first, the composed config where the
    record is silent."""
    cfg = _load_yaml(d / ".hydra" / "config.yaml")
    cfg = cfg if isinstance(cfg, dict) else None
    overrides = _load_yaml(d / ".hydra" / "overrides.yaml")
    mpath = d / "metrics.json"
    record, reason = _read_record(mpath)
    named = record.task if record is not None and record.task not in ("", NO_TASK) else None
    task = _task_name(named or _get(cfg, "task"))
    if record is not None and task in EVALUATED_TASKS and not record.val:
        reason = "metrics.json has no validation metrics (the job raised before evaluating)"
    bench = None
    if task == "bench":  # the latency report is bench.json beside metrics.json
        bench = _bench_summary(_bench_report(d, record))
        if bench is not None and not bench["checkpoint"]:  # the timed weights, from the job
            bench["checkpoint"] = (record.checkpoint if record else None) or _get(cfg, "ckpt_path")
        reason = None if bench else "no bench.json (the benchmark raised or is still running)"
    if reason and record is not None and record.status == "failed" and record.error:
        reason += f"; it raised {_first_line(record.error)}"
    corruption = _get(cfg, "eval", "corruption") or (record.corruption if record else None) or {}
    info = record.data if record is not None else None
    source = info.source if info else None
    if _get(cfg, "data", "source", "split_file") == "av1_real":
        source = "av1_real"  # the small real subset is its own data setting
    ks = (info.ks if info else None) or _get(cfg, "data", "ks")
    # a record leaves unset fields out of the file (RunRecord.to_dict): None means "not said"
    seed = record.seed if record is not None and record.seed is not None else _get(cfg, "seed")
    return {
        "dir": str(d),
        "log": str(_log_file(d, task)),
        "status": "failed" if reason else "ok",
        "reason": reason,
        "task": task,
        "run_name": str((record.run_name if record else None) or _get(cfg, "run_name") or d.name),
        "seed": seed if isinstance(seed, int) else None,
        "tags": list((record.tags if record else None) or _get(cfg, "tags") or []),
        "data": {
            "source": source or _source_name(cfg),
            "convention": (info.convention if info else None) or _get(cfg, "data", "convention"),
            "ks": [int(k) for k in ks] if isinstance(ks, list) else [],
            "timing": info.timing if info else None,
        },
        "val": record.val if record else {},
        "test": record.test if record else {},
        "parameters": record.parameters if record else None,
        "epochs": record.epochs if record else None,
        "max_epochs": _get(cfg, "trainer", "max_epochs"),
        "train_scenes": _get(cfg, "data", "source", "num_scenes", "train"),
        "limit_train_batches": _get(cfg, "trainer", "limit_train_batches"),
        "git_revision": record.git_revision if record else None,
        "wall_time_s": record.wall_time_s if record else None,
        "finished": mpath.stat().st_mtime if mpath.is_file() else None,
        "overrides": list(overrides) if isinstance(overrides, list) else [],
        "corruption": {"outlier_rate": float(corruption.get("outlier_rate") or 0.0),
                       "noise_std": float(corruption.get("noise_std") or 0.0)},
        "bench": bench,
        "plots": list(record.plots) if record else [],
        "learning_curves": record.learning_curves if record else None,
    }


def _bench_report(d: Path, record: RunRecord | None) -> Path:
    """The job's bench.json: the one its record names (relative to the job directory), else the
    default name beside metrics.json."""
    if record is not None and record.report:
        return d / record.report  # an absolute report path replaces d
    return d / "bench.json"


def _bench_summary(path: Path) -> BenchSummary | None:
    """The parts of a bench.json the latency table uses, or None if it is absent/unreadable."""
    try:
        b = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(b, dict):
        return None
    main = f"model[{_get(b, 'backend', 'name', default='eager')}]"
    out: BenchSummary = {
        "cpu": _get(b, "cpu", "model"), "threads": b.get("threads"), "torch": b.get("torch"),
        "backend": _get(b, "backend", "name"), "checkpoint": b.get("checkpoint"),
        "mean_agents": _get(b, "scenes", "mean_agents"), "load_avg": b.get("load_avg_start"),
        "latency_ms": {}, "main_runner": main,
        "iters": _get(b, "config", "iters"), "warmup": _get(b, "config", "warmup"),
        "rounds": _get(b, "config", "rounds"),
        "ops": _get(b, "batches", "1", "operator_calls", "model[eager]", "top_level"),
        "peak_fraction": {}, "largest_batch": None, "peers": {}}
    batches = b.get("batches") or {}
    for bs, entry in batches.items():
        for runner, stats in (entry.get("timings") or {}).items():
            if runner in (main, "model[eager]"):
                out["latency_ms"].setdefault(runner, {})[str(bs)] = stats.get("median_ms")
            elif runner.startswith("peer_") and runner.endswith("[eager]"):
                peer = out["peers"].setdefault(runner.split("[")[0], {"latency_ms": {}})
                peer["latency_ms"][str(bs)] = stats.get("median_ms")
                if str(bs) == "1":
                    peer["ops"] = _get(entry, "operator_calls", runner, "top_level")
    sizes = [int(bs) for bs in batches if str(bs).isdigit()]
    if sizes:
        out["largest_batch"] = max(sizes)
        largest = batches[str(out["largest_batch"])].get("timings") or {}
        out["peak_fraction"] = {runner: stats["fraction_of_fp32_peak"]
                                for runner, stats in largest.items()
                                if runner in (main, "model[eager]")
                                and isinstance(stats.get("fraction_of_fp32_peak"), (int, float))}
        for name, peer in out["peers"].items():
            peer["peak_fraction"] = _get(largest, f"{name}[eager]", "fraction_of_fp32_peak")
    return out
