"""Lightning callbacks of an mfp run: provenance in every checkpoint, validation-scene plots.

`RunInfo` stores, under `checkpoint["mfp"]`, what `mfp.checkpoints.check_checkpoint` checks
when a run resumes or evaluates: the composed config, the git revision, the data's cache keys
and the wandb run id.
"""

from __future__ import annotations

import lightning as L
import torch


class RunInfo(L.Callback):
    """Stores the run's provenance in every checkpoint."""

    def __init__(self, info: dict):
        self.info = dict(info)

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        info = dict(self.info)
        for lg in trainer.loggers:
            if type(lg).__name__ == "WandbLogger":
                info["wandb_id"] = getattr(lg, "version", None)
        checkpoint["mfp"] = info


class PlotValidationScenes(L.Callback):
    """Plots a fixed set of validation scenes with the current predictions every N epochs.

    The scenes are chosen once (balanced over straight / left / right, see
    `mfp.viz.choose_examples`); each plot goes to `dirpath/val_epoch_<epoch>.png` and to the
    dashboards: a wandb image and a TensorBoard figure under `val/scenes`.
    """

    def __init__(self, dirpath: str, every_n_epochs: int = 2, num_scenes: int = 8, cols: int = 4,
                 seed: int = 0):
        self.dirpath = dirpath
        self.every = max(1, int(every_n_epochs))
        self.num_scenes = int(num_scenes)
        self.cols = int(cols)
        self.seed = int(seed)
        self.indices: list[int] | None = None

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero or trainer.state.fn != "fit":
            return
        epoch = trainer.current_epoch
        last = trainer.max_epochs is not None and epoch + 1 >= trainer.max_epochs
        if epoch % self.every != 0 and not last:
            return
        dm = trainer.datamodule
        ds = getattr(dm, "datasets", {}).get("val") if dm is not None else None
        if ds is None or len(ds) == 0:
            return
        from mfp import viz  # matplotlib: loaded once plotting starts, not by every run

        if self.indices is None:
            self.indices = viz.choose_examples(ds, self.num_scenes, seed=self.seed)
        batch = ds.__getitems__(self.indices)
        was_training = pl_module.training
        pl_module.eval()
        with torch.no_grad():
            out = pl_module.net(batch.to(pl_module.device))
        pl_module.train(was_training)
        out = {k: v.cpu() for k, v in out.items()}
        if not all(bool(torch.isfinite(v).all()) for v in out.values()):
            return  # a diverged model: nothing to draw, the training module stops the run
        fig = viz.plot_grid(viz.batch_items(batch, out), cols=self.cols,
                            suptitle=f"validation scenes, epoch {epoch}")
        for lg in trainer.loggers:
            name = type(lg).__name__
            if name == "TensorBoardLogger":
                lg.experiment.add_figure("val/scenes", fig, global_step=trainer.global_step,
                                         close=False)
        path = viz.save(fig, f"{self.dirpath}/val_epoch_{epoch:03d}.png")
        for lg in trainer.loggers:
            if type(lg).__name__ == "WandbLogger":
                lg.log_image(key="val/scenes", images=[str(path)], step=trainer.global_step)
