"""The entry point: `python -m mfp.run [task=train|eval|predict|plot|bench|export] [overrides]`.

Reads like the procedure: apply the process settings (mfp.runtime), run the task
(`mfp.tasks.TASKS[cfg.task]`, which builds everything through mfp.build) and write its run
record as `metrics.json` into the run directory, also when the task raises (`status: failed`
and the `error`), then return the metric a sweeper optimises.

- train: fit (resuming with `ckpt_path=last` or a path), then validate and test the best
  checkpoint; parameter-free baselines are only evaluated.
- eval: validate and test a checkpoint (`ckpt_path=...`).
- predict: predictions of the predict split in the data set's global frame, plus the data set's
  submission file where a writer exists.
- plot: a grid of scenes with their predictions and one PNG per scene.
- bench / export: latency protocol and deployable exports (mfp.bench, mfp.export); their own
  reports (bench.json, export.json) are named in the record's `report`.

Failures: a single run re-raises; a multirun job logs the traceback to its `<task>.log` and
returns NaN instead, so the sweep's other jobs still run (Hydra's sweepers stop a sweep at a job
that raises) and experiments/tables.py marks the row.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

os.environ.setdefault("WANDB_MODE", "offline")  # no network at run time unless asked for
os.environ.setdefault("WANDB_SILENT", "true")

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from mfp.build import CONF_DIR  # noqa: E402
from mfp.record import RunRecord  # noqa: E402
from mfp.runtime import tune_malloc  # noqa: E402
from mfp.tasks import TASKS  # noqa: E402

log = logging.getLogger("mfp.run")


def output_dir(cfg: DictConfig) -> Path:
    """The run directory: `paths.output_dir`, or Hydra's when that is left empty."""
    if cfg.paths.get("output_dir"):
        return Path(cfg.paths.output_dir)
    return Path(HydraConfig.get().runtime.output_dir)


def run(cfg: DictConfig) -> float | None:
    """Run `cfg.task` and write its metrics.json; returns `cfg.optimized_metric` where the task
    computes it (None otherwise)."""
    started = time.perf_counter()
    if (cfg.get("runtime") or {}).get("tune_malloc", True):
        tune_malloc()
    out = output_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.get("print_config", True):
        print(OmegaConf.to_yaml(cfg, resolve=True))
    task = str(cfg.task)
    record = RunRecord(task=task, run_name=str(cfg.run_name), tags=list(cfg.tags),
                       seed=int(cfg.seed))
    try:
        TASKS[task](cfg, out, record)
        record.status = "ok"
    except BaseException as err:
        record.status = "failed"
        record.error = f"{type(err).__name__}: {err}"
        raise
    finally:
        record.wall_time_s = time.perf_counter() - started
        record.write(out / "metrics.json")
    metric = cfg.get("optimized_metric")
    return record.metric(str(metric)) if metric else None


def _in_multirun() -> bool:
    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # no Hydra config: called as a function
        return False


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float | None:
    """A single run raises on failure. A multirun job that raises is logged (with its traceback,
    in the job's <task>.log), recorded in its metrics.json (`status: failed`, `error`) and
    returns NaN, so the sweep's other jobs still run and keep their results (a sweeper such as
    Optuna records the trial as failed); experiments/tables.py marks its row failed."""
    if not _in_multirun():
        return run(cfg)
    try:
        return run(cfg)
    except Exception as err:  # noqa: BLE001 - one failed job must not end the sweep
        log.exception("this job failed (%s: %s); the sweep's other jobs go on", type(err).__name__,
                      err)
        return float("nan")


if __name__ == "__main__":
    main()
