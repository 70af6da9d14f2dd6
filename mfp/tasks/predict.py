"""`task=predict`: predictions of the predict split in the data set's global frame.

Writes `predictions.npz` (scene_id, traj [N, K, T_f, 2], probs [N, K]) and, where the data set
has a submission format (mfp.data.writers), its submission file, both atomically. What they lack
against the split is said, never left to be found by the benchmark's server: the split's scenes
that were not predicted and the inputs skipped while reading (`on_error=skip`) go to the log
and to metrics.json's `missing_predictions` (count, ids, skipped files with their reasons).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from mfp.data import writers
from mfp.record import RunRecord
from mfp.tasks.session import require_checkpoint, session

log = logging.getLogger(__name__)

SUBMISSION_FILES = {  # source name -> (writer in mfp.data.writers, file name)
    "argoverse": (writers.write_argoverse_h5, "submission.h5"),
    "nuscenes": (writers.write_nuscenes_json, "submission.json"),
    "av2": (writers.write_av2_parquet, "submission.parquet"),
}


def gather(trainer, ids: list, traj: np.ndarray, probs: np.ndarray):
    """All ranks' predictions on every rank (DDP), each scene once; one rank's own otherwise."""
    if trainer.world_size <= 1 or not torch.distributed.is_initialized():
        return ids, traj, probs
    parts = [None] * trainer.world_size
    torch.distributed.all_gather_object(parts, (ids, traj, probs))
    seen, out_ids, out_traj, out_probs = set(), [], [], []
    for p_ids, p_traj, p_probs in parts:  # a DistributedSampler may repeat scenes to even out
        for i, sid in enumerate(p_ids):
            if sid not in seen:
                seen.add(sid)
                out_ids.append(sid)
                out_traj.append(p_traj[i])
                out_probs.append(p_probs[i])
    return out_ids, np.stack(out_traj), np.stack(out_probs)


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    with session(cfg, out, record, stage="predict", roles=("predict",)) as s:
        require_checkpoint("predict", s)
        record.checkpoint = s.ckpt
        batches = s.trainer.predict(s.module, datamodule=s.datamodule, **s.fit_kwargs())
        ids = [sid for b in batches for sid in b["scene_id"]]
        traj = torch.cat([b["traj"] for b in batches]).numpy()
        probs = torch.cat([b["probs"] for b in batches]).numpy()
        ids, traj, probs = gather(s.trainer, ids, traj, probs)
        record.num_predictions = len(ids)
        if not s.trainer.is_global_zero:
            return
        record.predictions = str(writers.write_predictions_npz(out / "predictions.npz", ids,
                                                               traj, probs))
        name = s.datamodule.source.name
        if name in SUBMISSION_FILES:
            write, filename = SUBMISSION_FILES[name]
            record.submission = str(write(out / filename, ids, traj, probs))
        dm = s.datamodule
        split = dm.splits["predict"]
        report = writers.completeness(dm.dataset("predict").scene_ids(), ids,
                                      dm.source.skip_report(split))
        record.missing_predictions = report
        if report["count"]:
            shown = report["ids"][:5] + [r["file"] for r in report["skipped_inputs"][:5]]
            log.warning("the predictions of split %r lack %d of its sequences (%d scenes not "
                        "predicted, %d inputs skipped while reading; first %s): listed under "
                        "missing_predictions in %s", split, report["count"], len(report["ids"]),
                        len(report["skipped_inputs"]), shown, out / "metrics.json")
        else:
            log.info("predictions complete: all %d scenes of split %r", len(ids), split)
