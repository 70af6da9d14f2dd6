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

Failures: a user's mistake (a config value `mfp.config.validate` refuses, an override Hydra
cannot compose, an `InputError` in a data file, a missing file, a checkpoint that does not fit)
prints one message naming the key or file and the fix, without a traceback, and exits with
status 2; any other error keeps its traceback (exit status 1), and `HYDRA_FULL_ERROR=1` shows
the full traceback of both. A run whose directory another live run holds (two runs of one
run_name started in the same second; mfp.rundir) stops the same way before it writes anything.
A multirun job that fails logs its traceback to its `<task>.log` and returns NaN instead, so the
sweep's other jobs still run (Hydra's sweepers stop a sweep at a job that raises) and
experiments/tables.py marks the row.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from contextlib import nullcontext
from pathlib import Path

os.environ.setdefault("WANDB_MODE", "offline")  # no network at run time unless asked for
os.environ.setdefault("WANDB_SILENT", "true")

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.errors import InstantiationException  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from omegaconf.errors import MissingMandatoryValue  # noqa: E402

from mfp.build import CONF_DIR  # noqa: E402
from mfp.checkpoints import CheckpointMismatchError  # noqa: E402
from mfp.config import ConfigError, validate  # noqa: E402
from mfp.data.sources._inputs import InputError  # noqa: E402
from mfp.distributed import arm_launched_rank, is_global_zero  # noqa: E402
from mfp.lit import ModelDivergedError  # noqa: E402
from mfp.record import RunRecord  # noqa: E402
from mfp.rundir import RunDirectoryInUse, holding  # noqa: E402
from mfp.runtime import tune_malloc  # noqa: E402
from mfp.tasks import TASKS  # noqa: E402

log = logging.getLogger("mfp.run")

# A user's mistake, told as one message (exit status 2) rather than a traceback
USER_ERRORS = (ConfigError, InputError, CheckpointMismatchError, FileNotFoundError,
               MissingMandatoryValue, RunDirectoryInUse)
USAGE_EXIT = 2
_task_started = False  # False while Hydra composes: an error then is the command line's


def output_dir(cfg: DictConfig) -> Path:
    """The run directory: `paths.output_dir`, or Hydra's when that is left empty."""
    if cfg.paths.get("output_dir"):
        return Path(cfg.paths.output_dir)
    return Path(HydraConfig.get().runtime.output_dir)


def run(cfg: DictConfig) -> float | None:
    """Run `cfg.task` and write its metrics.json; returns `cfg.optimized_metric` where the task
    computes it (None otherwise)."""
    started = time.perf_counter()
    arm_launched_rank()  # a DDP rank this run's launcher started dies with it
    out = output_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    writer = is_global_zero()  # one writer per run, whatever the number of processes
    # before anything is written: a concurrent run of the same directory stops here
    with holding(out) if writer else nullcontext():
        record = _run_task(cfg, out, started, writer)
    metric = cfg.get("optimized_metric")
    return record.metric(str(metric)) if metric else None


def _run_task(cfg: DictConfig, out: Path, started: float, writer: bool) -> RunRecord:
    """The task and its run record, written as metrics.json by the `writer` process also when
    the task raises."""
    task = str(cfg.task)
    record = RunRecord(task=task, run_name=str(cfg.run_name), tags=list(cfg.tags),
                       seed=cfg.seed if isinstance(cfg.seed, int) else None)
    try:
        validate(cfg)
        if (cfg.get("runtime") or {}).get("tune_malloc", True):
            tune_malloc()
        if cfg.get("print_config", True):
            print(OmegaConf.to_yaml(cfg, resolve=True))
        TASKS[task](cfg, out, record)
        record.status = "ok"
    except BaseException as err:
        record.status = "diverged" if isinstance(err, ModelDivergedError) else "failed"
        record.error = f"{type(err).__name__}: {err}"
        raise
    finally:
        record.wall_time_s = time.perf_counter() - started
        if writer:
            record.write(out / "metrics.json")
    return record


def _in_multirun() -> bool:
    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # no Hydra config: called as a function
        return False


def user_error(err: BaseException) -> BaseException | None:
    """The error to tell the user when `err` comes from a user's mistake (one of USER_ERRORS,
    itself or as the cause of a wrapper such as the cache build's CacheError), else None.

    Hydra's wrapper of a constructor's error is looked through, as its message only repeats the
    cause; other wrappers are told, as they add where the mistake struck.
    """
    while isinstance(err, InstantiationException) and err.__cause__ is not None:
        err = err.__cause__
    cause: BaseException | None = err
    for _ in range(8):  # a cause chain is short; the bound guards against a cycle
        if cause is None:
            return None
        if isinstance(cause, USER_ERRORS):
            return err
        cause = cause.__cause__
    return None


def _full_error() -> bool:
    return os.environ.get("HYDRA_FULL_ERROR", "") not in ("", "0")


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float | None:
    """A single run that fails on a user's mistake prints its message and exits with status 2;
    other errors raise (Hydra prints their traceback). A multirun job that raises is logged
    (with its traceback, in the job's <task>.log), recorded in its metrics.json (`status:
    failed`, `error`) and returns NaN, so the sweep's other jobs still run and keep their
    results (a sweeper such as Optuna records the trial as failed); experiments/tables.py
    marks its row failed."""
    global _task_started
    _task_started = True
    if _in_multirun():
        try:
            return run(cfg)
        except Exception as err:  # noqa: BLE001 - one failed job must not end the sweep
            log.exception("this job failed (%s: %s); the sweep's other jobs go on",
                          type(err).__name__, err)
            return float("nan")
    try:
        return run(cfg)
    except Exception as err:
        mistake = user_error(err)
        if mistake is None or _full_error():
            raise
        print(f"error: {mistake}\n(HYDRA_FULL_ERROR=1 shows the traceback)", file=sys.stderr)
        raise SystemExit(USAGE_EXIT) from None


def cli() -> None:
    """`python -m mfp.run`: Hydra's command line, where an override Hydra cannot compose (an
    unknown key, a value of the wrong type, a missing config group option) also exits with
    status 2. Hydra has printed its message by then."""
    try:
        main()
    except SystemExit as done:
        if done.code == 1 and not _task_started and not _full_error():
            raise SystemExit(USAGE_EXIT) from None
        raise


if __name__ == "__main__":
    cli()
