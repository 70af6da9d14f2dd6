"""`task=plot`: a grid of scenes with predictions and one PNG per scene, balanced over
manoeuvres (straight / left / right, mfp.viz.choose_examples), under `eval.corruption` when set.
"""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig

from mfp.checkpoints import load_weights
from mfp.distributed import is_global_zero
from mfp.record import RunRecord
from mfp.tasks.session import require_checkpoint, session

SPLIT_ROLES = {"train": "train", "val": "val", "test": "test"}


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    from mfp import viz  # matplotlib: loaded by the one task that plots, not by every run

    pcfg = cfg.get("plot") or {}
    role = SPLIT_ROLES.get(pcfg.get("split", "val"), "val")
    with session(cfg, out, record, stage=None, roles=(role,)) as s:
        require_checkpoint("plot", s)
        record.checkpoint = s.ckpt
        if not is_global_zero():  # one process draws the figures
            return
        if s.ckpt is not None:
            load_weights(s.net, s.ckpt, ckpt=s.saved)
        ds = s.datamodule.dataset(role)
        idx = viz.choose_examples(ds, int(pcfg.get("num_scenes", 16)),
                                  seed=int(pcfg.get("seed", 0)))
        batch = ds.__getitems__(idx)
        if s.datamodule.corruption is not None:
            batch = s.datamodule.corruption(batch)
        s.net.eval()
        with torch.no_grad():
            pred = s.net(batch)
        items = viz.batch_items(batch, pred)
        grid = viz.plot_grid(items, cols=int(pcfg.get("cols", 4)),
                             suptitle=f"{cfg.run_name}: {role} scenes")
        files = [str(viz.save(grid, out / "plots" / "scenes.png"))]
        for item, sid in zip(items, batch.scene_id):
            fig = viz.plot_grid([item], cols=1, size=4.5)
            safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in sid)
            files.append(str(viz.save(fig, out / "plots" / f"scene_{safe}.png")))
        record.plots = files
