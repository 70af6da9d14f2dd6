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

import torch
from omegaconf import DictConfig

from mfp.config import ConfigError
from mfp.data import writers
from mfp.distributed import gather_predictions, is_global_zero
from mfp.record import RunRecord
from mfp.tasks.session import require_checkpoint, session

log = logging.getLogger(__name__)

SUBMISSION_FILES = {  # source name -> (writer in mfp.data.writers, file name)
    "argoverse": (writers.write_argoverse_h5, "submission.h5"),
    "nuscenes": (writers.write_nuscenes_json, "submission.json"),
    "av2": (writers.write_av2_parquet, "submission.parquet"),
}


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    with session(cfg, out, record, stage="predict", roles=("predict",)) as s:
        require_checkpoint("predict", s)
        record.checkpoint = s.ckpt
        batches = s.trainer.predict(s.module, datamodule=s.datamodule, **s.fit_kwargs())
        if batches is None:  # spawn strategies hand no predictions back to the launching process
            raise ConfigError(f"task=predict cannot collect predictions under "
                              f"{type(s.trainer.strategy).__name__} (a spawn strategy); use "
                              "trainer.strategy=ddp (trainer=ddp, trainer=ddp_cpu) or one device")
        ids = [sid for b in batches for sid in b["scene_id"]]
        traj = torch.cat([b["traj"] for b in batches]).numpy()
        probs = torch.cat([b["probs"] for b in batches]).numpy()
        # every rank's predictions, each scene once (evaluation samplers may repeat scenes)
        ids, traj, probs = gather_predictions(ids, traj, probs)
        record.num_predictions = len(ids)
        if not is_global_zero():  # rank 0 alone writes the files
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
