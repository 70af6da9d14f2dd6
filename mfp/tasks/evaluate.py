"""`task=eval`: validate and test a checkpoint (`ckpt_path=...`; parameter-free models need none).

The test split is evaluated where the data set has one with ground truth (benchmark test sets
without futures are for `task=predict`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from mfp.record import RunRecord
from mfp.tasks.session import Session, require_checkpoint, session

log = logging.getLogger(__name__)


def _scalars(metrics: list[dict] | None) -> dict[str, float]:
    """Lightning's per-dataloader metric dicts as one {name: float}."""
    return {k: float(v) for d in metrics or [] for k, v in d.items()}


def validate_and_test(s: Session, ckpt: str | None, record: RunRecord) -> None:
    """Fill `record.val` (and `record.test` where the test split has futures) from `ckpt`'s
    weights, or from the module's current weights when `ckpt` is None."""
    kw = {"ckpt_path": ckpt} if ckpt else {}
    dm = s.datamodule
    if dm.splits.get("val") in dm.source.splits():
        record.val = _scalars(s.trainer.validate(s.module, datamodule=dm, verbose=False, **kw))
    else:  # a folder with a test split only (a split file that lists only `test`)
        log.info("the data has no %r split: evaluating the test split alone",
                 dm.splits.get("val"))
    if "test" not in dm.datasets and not dm.splits.get("test"):
        return
    try:
        dm.setup("test")
    except (KeyError, FileNotFoundError) as err:  # the source has no test split
        log.info("no test split: %s", err)
        return
    if dm.datasets["test"].has_future:
        record.test = _scalars(s.trainer.test(s.module, datamodule=dm, verbose=False, **kw))


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    # Without a checkpoint (a parameter-free baseline) nothing has recorded the patch loss's
    # `scale: auto`: the training split supplies it, so the reported losses equal task=train's
    roles = ("val", "test") if cfg.get("ckpt_path") else ("train", "val", "test")
    with session(cfg, out, record, stage=None, roles=roles) as s:
        require_checkpoint("eval", s)
        record.checkpoint = s.ckpt
        validate_and_test(s, s.ckpt, record)
