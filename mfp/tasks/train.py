"""`task=train`: fit (resuming with `ckpt_path=last` or a path), then validate and test the best
checkpoint.

A model without trainable parameters (the constant-velocity baseline) is not fitted: it is
evaluated and writes the same metrics.json, so baselines sit beside learned models. Resuming
continues bit-identically on CPU: checkpoints carry every RNG state and the position in the
epoch's batch order, and are written atomically (mfp.checkpoints.AtomicCheckpointIO).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from omegaconf import DictConfig

from mfp.distributed import is_global_zero
from mfp.record import RunRecord
from mfp.tasks.evaluate import validate_and_test
from mfp.tasks.session import session

log = logging.getLogger(__name__)


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    try:
        with session(cfg, out, record, stage="fit", roles=("train", "val", "test")) as s:
            best = None
            if s.module.trainable:
                started = time.perf_counter()
                try:
                    s.trainer.fit(s.module, datamodule=s.datamodule, ckpt_path=s.ckpt)
                finally:
                    record.skipped_nonfinite_steps = int(s.module.skipped_steps)
                record.fit_time_s = time.perf_counter() - started
                record.epochs = int(s.trainer.current_epoch)
                best = getattr(s.trainer.checkpoint_callback, "best_model_path", "") or None
                record.best_checkpoint = best
            validate_and_test(s, best, record)
    finally:
        if is_global_zero():
            plot_learning_curves(out, str(cfg.data.get("main_metric")
                                          or cfg.get("optimized_metric")), record)


def plot_learning_curves(out: Path, main_metric: str, record: RunRecord) -> None:
    """Learning curves from the CSV log of this run (if it logged one while training)."""
    csv_path = out / "csv" / "metrics.csv"
    if not csv_path.exists():
        return
    from mfp import viz  # matplotlib: imported only when there is something to plot

    try:
        record.learning_curves = str(viz.plot_learning_curves(
            csv_path, out / "plots" / "learning_curves.png", main_metric))
    except Exception as err:  # noqa: BLE001 - a plot must never cost the run its metrics.json
        log.warning("learning curves not plotted: %s", err)
