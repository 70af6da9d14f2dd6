"""Loggers that keep a run's history when it resumes (`ckpt_path=last`).

Lightning's CSV logger deletes `metrics.csv` when its directory already holds one, so a resumed
run used to lose every row written before the interruption. `ResumableCSVLogger` instead reads
the rows back, drops those logged after the checkpoint it resumes from (they are logged again,
by the same steps, after the resume) and appends the new ones, so the file reads like one
uninterrupted run: each (step, metric) at most once. TensorBoard gets the same effect from the
event reader's `purge_step` (events after the checkpoint's step are discarded when the new
events continue in the same directory); wandb resumes its run id (mfp.build.build_loggers).
"""

from __future__ import annotations

import csv
import logging
import os

from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.loggers.logger import rank_zero_experiment

log = logging.getLogger(__name__)


class _KeepingWriter(ExperimentWriter):
    """ExperimentWriter that keeps the rows of an earlier session up to `resume_step`."""

    def __init__(self, log_dir: str, resume_step: int) -> None:
        self.resume_step = int(resume_step)
        super().__init__(log_dir=log_dir)

    def _check_log_dir_exists(self) -> None:
        # the parent deletes metrics.csv here; cut it back to the checkpoint's step instead
        if not os.path.isfile(self.metrics_file_path):
            return
        keys, rows = _read(self.metrics_file_path)
        kept = [r for r in rows if (s := _step(r)) is not None and s <= self.resume_step]
        _write(self.metrics_file_path, keys, kept)
        self.metrics_keys = [k for k in keys if k]
        log.info("resuming at step %d: %d earlier rows of %s kept, %d logged after that step "
                 "dropped (those steps run again)", self.resume_step, len(kept),
                 self.metrics_file_path, len(rows) - len(kept))

    def save(self) -> None:
        # a step at or before the checkpoint that the resumed run logs again replaces the kept
        # row with the same metrics, so each (step, metric) appears once
        again: dict[int, set] = {}
        for row in self.metrics:
            s = _step(row)
            if s is not None and s <= self.resume_step:
                again.setdefault(s, set()).update(k for k in row if k not in ("step", "epoch"))
        if again and os.path.isfile(self.metrics_file_path):
            keys, rows = _read(self.metrics_file_path)
            rows = [r for r in rows if not (_step(r) in again and {
                k for k, v in r.items() if v not in ("", None) and k not in ("step", "epoch")}
                <= again[_step(r)])]
            _write(self.metrics_file_path, keys, rows)
        super().save()


def _read(path: str) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def _write(path: str, keys: list[str], rows: list[dict]) -> None:
    """Rewrite the CSV atomically: a kill leaves the old or the new file, never half of one."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _step(row: dict) -> int | None:
    try:
        return int(float(row.get("step", "")))
    except (TypeError, ValueError):
        return None


class ResumableCSVLogger(CSVLogger):
    """Lightning's CSVLogger that keeps the earlier rows when the run resumes.

    Args:
        resume_step: the global step of the checkpoint the run resumes from (None: a fresh run,
            Lightning's behaviour).
        other arguments: as `lightning.pytorch.loggers.CSVLogger`.
    """

    def __init__(self, *args, resume_step: int | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.resume_step = resume_step

    @property
    @rank_zero_experiment
    def experiment(self) -> ExperimentWriter:
        if self._experiment is not None:
            return self._experiment
        if self.resume_step is None:
            return super().experiment
        self._fs.makedirs(self.root_dir, exist_ok=True)
        self._experiment = _KeepingWriter(self.log_dir, self.resume_step)
        return self._experiment
