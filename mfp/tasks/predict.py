"""`task=predict`: predictions of the predict split in the data set's global frame.

Writes `predictions.npz` (scene_id, traj [N, K, T_f, 2], probs [N, K]) and, where the data set
has a submission format (mfp.data.writers), its submission file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from mfp.data import writers
from mfp.record import RunRecord
from mfp.tasks.session import require_checkpoint, session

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
        path = out / "predictions.npz"
        np.savez(path, scene_id=np.array(ids), traj=traj, probs=probs)
        record.predictions = str(path)
        name = s.datamodule.source.name
        if name in SUBMISSION_FILES:
            write, filename = SUBMISSION_FILES[name]
            record.submission = str(write(out / filename, ids, traj, probs))
