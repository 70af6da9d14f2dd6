"""Run directories as `python -m mfp.run` leaves them, for the tests of experiments/: a job's
`.hydra/config.yaml` and `overrides.yaml`, its log, and a `metrics.json` written by
`mfp.record.RunRecord` (or none, for a killed job), plus helpers that read cells of a rendered
Markdown table."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from mfp.record import DataInfo, RunRecord

ARGO = {"source": "synthetic", "convention": "argoverse", "ks": [6],
        "timing": {"dt": 0.1, "t_hist": 20, "t_fut": 30}}
NUSC = {"source": "synthetic", "convention": "nuscenes", "ks": [5, 10],
        "timing": {"dt": 0.5, "t_hist": 5, "t_fut": 12}}
ETH = {"convention": "nuscenes", "ks": [20], "timing": {"dt": 0.4, "t_hist": 8, "t_fut": 12}}


def stage_metrics(stage: str, ks, base: float, drop=()) -> dict:
    """Realistic per-stage metrics: the four table metrics per K, manoeuvre breakdowns, losses.

    minADE_K = base * 6 / K, minFDE_K = 2.1 times that, MR_K = 0.1 * base, brierFDE_K = 2.6 *
    base * 6 / K; each also `/left_turn` at 1.1 times the value."""
    out = {f"{stage}/loss": base * 2.0, f"{stage}/loss_reg": base * 1.5}
    for k in ks:
        scale = 6.0 / k
        values = {"minADE": base * scale, "minFDE": 2.1 * base * scale, "MR": 0.1 * base,
                  "brierFDE": 2.6 * base * scale}
        for name, v in values.items():
            if name in drop:
                continue
            out[f"{stage}/{name}_{k}"] = v
            out[f"{stage}/{name}_{k}/left_turn"] = v * 1.1
    return out


def make_job(root: Path, name: str, run_name: str, seed: int, base: float | None, *,
             data=ARGO, tags=(), status="ok", drop=(), epochs=8, train_scenes=6000,
             parameters=473827, git="abc123") -> Path:
    """A training job directory `root/name`.

    status: 'ok' (full metrics.json), 'no_val' (the metrics.json of a job that raised during
    fit: status failed, no metrics), 'missing' (killed: .hydra and the log only).
    """
    d = root / name
    (d / ".hydra").mkdir(parents=True)
    (d / "checkpoints").mkdir()
    cfg = {
        "task": "train", "run_name": run_name, "seed": seed, "tags": list(tags) or ["default"],
        "data": {"_target_": "mfp.data.datamodule.TrajectoryDataModule",
                 "source": {"_target_": "mfp.data.sources.synthetic.SyntheticSource",
                            "preset": data["convention"], "seed": 0,
                            "num_scenes": {"train": train_scenes, "val": 1000, "test": 1000}},
                 "convention": data["convention"], "ks": list(data["ks"]),
                 "num_modes": max(data["ks"]), "seed": "${seed}",
                 "main_metric": f"val/minFDE_{max(data['ks'])}"},
        "trainer": {"_target_": "lightning.Trainer", "max_epochs": epochs},
        "paths": {"log_dir": "logs", "output_dir": "${hydra:runtime.output_dir}"},
    }
    (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    overrides = [f"seed={seed}"] + ([f"+experiment={run_name}"] if run_name != "mfp" else [])
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (d / "train.log").write_text("[INFO] training\n" + ("Traceback ...\n" if status != "ok" else ""))
    if status == "missing":
        return d
    record = RunRecord(task="train", run_name=run_name, tags=list(tags) or ["default"],
                       seed=seed, git_revision=git, parameters=parameters,
                       trainable_parameters=parameters, wall_time_s=120.0 + seed,
                       data=DataInfo.from_dict(data),
                       cache_keys={"train": "k1", "val": "k2", "test": "k3"})
    if status == "ok":
        record.status = "ok"
        if parameters:  # run.py fits (and records epochs) only models with parameters
            record.fit_time_s, record.epochs = 100.0, epochs
        record.val = stage_metrics("val", data["ks"], base, drop)
        record.test = stage_metrics("test", data["ks"], base * 1.05, drop)
    else:
        record.status, record.error = "failed", "RuntimeError: raised during fit"
    record.write(d / "metrics.json")
    return d


def edit_job(d: Path, cfg_update=None, metrics_update=None) -> Path:
    """Change a `make_job` directory's config / metrics.json (nested dicts are merged)."""
    def merge(a, b):
        for k, v in b.items():
            a[k] = merge(a.get(k, {}), v) if isinstance(v, dict) and isinstance(a.get(k), dict) else v
        return a
    if cfg_update:
        p = d / ".hydra" / "config.yaml"
        p.write_text(yaml.safe_dump(merge(yaml.safe_load(p.read_text()), cfg_update)))
    if metrics_update:
        p = d / "metrics.json"
        p.write_text(json.dumps(merge(json.loads(p.read_text()), metrics_update)))
    return d


def make_logs(root: Path) -> Path:
    """Two multiruns and a single run, like the README's Table 4/5 commands leave them:
    full model (3 seeds), ablation_tsam (3 seeds), ablation_ssam (all failed), ablation_filter
    (2 finished + 1 killed), ablation_trend (one seed without brierFDE), attention_dense, the CV
    baseline; plus a full model at the nuScenes timing. 17 job directories, 4 failed."""
    full = root / "logs/train/multiruns/2026-01-01_10-00-00_mfp"
    full.mkdir(parents=True)
    (full / "multirun.yaml").write_text("hydra: {}\n")
    for i, (seed, base) in enumerate([(1, 1.0), (2, 1.2), (3, 1.4)]):
        make_job(full, f"{i}_seed={seed}", "mfp", seed, base)
    abl = root / "logs/train/multiruns/2026-01-01_11-00-00_mfp"
    abl.mkdir(parents=True)
    (abl / "multirun.yaml").write_text("hydra: {}\n")
    n = 0

    def job(run_name, seed, base, **kw):
        nonlocal n
        make_job(abl, f"{n}_+experiment={run_name},seed={seed}", run_name, seed, base,
                 tags=["table4", run_name], **kw)
        n += 1

    for seed, base in [(1, 1.5), (2, 1.6), (3, 1.9)]:
        job("ablation_tsam", seed, base)
    for seed in (1, 2, 3):
        job("ablation_ssam", seed, None, status="missing" if seed == 2 else "no_val")
    job("ablation_filter", 1, 2.0)
    job("ablation_filter", 2, 2.2)
    job("ablation_filter", 3, None, status="missing")
    job("ablation_trend", 1, 1.1)
    job("ablation_trend", 2, 1.3, drop=("brierFDE",))
    job("attention_dense", 1, 1.7)
    runs = root / "logs/train/runs"
    runs.mkdir(parents=True)
    make_job(runs, "2026-01-01_12-00-00_baseline_cv", "baseline_cv", 42, 3.0, parameters=0,
             tags=["baseline", "constant_velocity"])
    make_job(runs, "2026-01-01_13-00-00_synthetic_nuscenes", "synthetic_nuscenes", 1, 0.8,
             data=NUSC, tags=["table1", "synthetic", "nuscenes_timing"], epochs=4,
             train_scenes=2000)
    return root / "logs"


def eth_logs(root: Path, folds=("eth", "hotel", "univ", "zara1", "zara2"),
             window=True) -> Path:
    """One ETH/UCY run of the full model (base 0.1 * fold number) and of the CV baseline
    (base 0.5) per fold; with `window`, also Social-GAN's per-window best-of-20 on the test
    split at 1.1 times the per-pedestrian values."""
    for i, fold in enumerate(folds):
        for name, base in (("ethucy", 0.1 * (i + 1)), ("baseline_cv", 0.5)):
            d = make_job(root, f"{fold}_{name}", name, 1, base,
                         data={**ETH, "source": f"ethucy_{fold}"},
                         parameters=0 if name == "baseline_cv" else 460937)
            if window:
                test = stage_metrics("test", [20], base * 1.05)
                edit_job(d, metrics_update={"test": {
                    f"test/{m}_20_window": 1.1 * test[f"test/{m}_20"] for m in ("minADE", "minFDE")}})
    return root


def corruption_logs(root: Path) -> Path:
    """The corruption study: `mfp` and `ablation_filter`, 2 seeds each, trained, then evaluated
    at outlier rates 0, 0.1, 0.3; their error grows by 0.5 x rate and 2 x rate."""
    for name in ("mfp", "ablation_filter"):
        for seed in (1, 2):
            make_job(root, f"train_{name}_{seed}", name, seed, 1.0)
            for rate in (0.0, 0.1, 0.3):
                growth = {"mfp": 0.5, "ablation_filter": 2.0}[name] * rate
                d = make_job(root, f"eval_{name}_{seed}_{rate}", name, seed,
                             (1.0 + growth) * (1 + 0.01 * seed), tags=["corruption_study"])
                edit_job(d, cfg_update={"task": "eval", "eval": {"corruption": {
                    "outlier_rate": rate, "noise_std": 0.0}}}, metrics_update={"task": "eval"})
    return root


def bench_job(root: Path, name: str, checkpoint: Path | None, median_ms: dict[str, float], *,
              backend: str = "eager", report: str | None = "bench.json",
             iters: int = 100, warmup: int = 10, rounds: int | None = None) -> Path:
    """A `task=bench` job: bench.json (median ms per batch size of `model[<backend>]`, of
    `iters` timed forwards in `rounds` rounds after `warmup` untimed ones) and, unless `report` is None, the
    metrics.json that names it."""
    d = root / name
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"task": "bench", "run_name": "mfp"}))
    bench = {"torch": "2.13.0", "threads": 2, "cpu": {"model": "Test CPU"},
             "backend": {"name": backend}, "scenes": {"mean_agents": 17.0},
             "config": {"iters": iters, "warmup": warmup, "backend": backend,
                        **({"rounds": rounds} if rounds is not None else {})},
             "batches": {bs: {"timings": {f"model[{backend}]": {"median_ms": ms}}}
                         for bs, ms in median_ms.items()}}
    if checkpoint is not None:
        bench["checkpoint"] = str(checkpoint)
    (d / (report or "bench.json")).write_text(json.dumps(bench))
    if report is not None:
        RunRecord(task="bench", status="ok", report=str(d / report)).write(d / "metrics.json")
    return d


def row_of(markdown: str, needle: str) -> list[str]:
    """The cells of the first Markdown table row containing `needle`."""
    for line in markdown.splitlines():
        if line.startswith("|") and needle in line:
            return [c.strip() for c in line.strip().strip("|").split(" | ")]
    raise AssertionError(f"no row with {needle!r} in\n{markdown}")


def cell(markdown: str, needle: str, column: str, first_cell: str) -> str:
    """The cell in `column` of the first row containing `needle`, in the table whose header
    starts with `first_cell`."""
    header = row_of(markdown, f"| {first_cell} |")
    return row_of(markdown, needle)[header.index(column)]
