"""One module per task; each has `run(cfg, out, record)`: it runs the task with the composed
config `cfg` in the run directory `out` and fills `record` (mfp.record.RunRecord), which
`mfp.run` writes as metrics.json whatever happens.

Add a task: a module here with `run`, an entry in TASKS, and its name in `mfp.config.Task`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from omegaconf import DictConfig

from mfp.record import RunRecord
from mfp.tasks import bench, evaluate, export, plot, predict, train

TaskFn = Callable[[DictConfig, Path, RunRecord], None]

TASKS: dict[str, TaskFn] = {
    "train": train.run,
    "eval": evaluate.run,
    "predict": predict.run,
    "plot": plot.run,
    "bench": bench.run,
    "export": export.run,
}
