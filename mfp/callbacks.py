"""Run provenance in checkpoints, and the check that refuses to resume against other data.

Every checkpoint carries, under `checkpoint["mfp"]`, the composed config, the git revision, the
cache keys of the data it was trained on and the wandb run id. Resuming (`ckpt_path=last`) or
evaluating checks those keys against the current data and refuses, naming both keys, when the
checkpoint was made from a different cache (another preprocessing config or other input files),
and refuses weights that do not fit the configured model, naming the parameters and the model
settings that differ. Checkpoints are read with `weights_only=True` (no pickled code runs);
besides the weights they carry every RNG state and the training order's position (see
`TrajectoryLitModule.on_save_checkpoint` and `TrajectoryDataModule.state_dict`).
"""

from __future__ import annotations

import os
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from mfp.data.cache import cache_dir


def cache_keys(datamodule) -> dict[str, str]:
    """{split: cache key} for the splits the data module serves."""
    keys = {}
    for split in datamodule._configured():
        _, key = cache_dir(datamodule.cache_root, datamodule.source, split)
        keys[split] = key
    return keys


class CheckpointMismatchError(RuntimeError):
    """A checkpoint that does not belong to this run's data or model."""


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoint writes that a kill cannot leave half done.

    Lightning writes `last.ckpt` in place: a job killed during that write leaves a truncated file
    and nothing to resume from. Here the checkpoint goes to a temporary file in the same folder,
    is flushed to disk and renamed over the old one, so `last.ckpt` is always the previous or
    the new checkpoint, whole. Remote paths (`s3://...`) keep Lightning's own writer.
    """

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        if "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            with open(tmp, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)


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


def load_checkpoint(path: str) -> dict:
    """Load a checkpoint safely (`weights_only=True`); a damaged file gives a clear error."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - a truncated or foreign file
        raise CheckpointMismatchError(
            f"cannot read checkpoint {path}: {type(err).__name__}: {err}. The file is damaged or "
            "not a Lightning checkpoint; pick another (e.g. the run's last.ckpt)") from err


def _config_differences(saved_yaml: str | None, now_yaml: str | None, section: str) -> list[str]:
    """`key: saved -> now` for the leaves of `section` that differ between two composed configs."""
    import yaml

    try:
        saved = (yaml.safe_load(saved_yaml or "") or {}).get(section)
        now = (yaml.safe_load(now_yaml or "") or {}).get(section)
    except (yaml.YAMLError, AttributeError):
        return []

    def leaves(d, prefix):
        if isinstance(d, dict):
            for k, v in d.items():
                yield from leaves(v, f"{prefix}.{k}")
        else:
            yield prefix, d

    a, b = dict(leaves(saved, section)), dict(leaves(now, section))
    return [f"{k}: {a.get(k, '<unset>')} in the checkpoint, {b.get(k, '<unset>')} now"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def check_model(path: str, ckpt: dict, module, info: dict | None, run_info: dict) -> None:
    """Refuse a checkpoint whose weights do not fit `module`, naming the parameters (and the
    model settings that differ, when the checkpoint carries its config)."""
    state = ckpt.get("state_dict")
    if not isinstance(state, dict):
        raise CheckpointMismatchError(f"checkpoint {path} holds no state_dict: it is not a "
                                      "Lightning checkpoint of an mfp model")
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} in the checkpoint, {tuple(v.shape)} here"
              for k, v in own.items() if k in state and hasattr(state[k], "shape")
              and tuple(state[k].shape) != tuple(v.shape)]
    if not (missing or unexpected or shapes):
        return
    parts = []
    if shapes:
        parts.append(f"{len(shapes)} weights differ in shape ({'; '.join(shapes[:3])})")
    if missing:
        parts.append(f"{len(missing)} weights of this model are missing (first {missing[:3]})")
    if unexpected:
        parts.append(f"{len(unexpected)} weights are not in this model (first {unexpected[:3]})")
    diffs = _config_differences((info or {}).get("config"), run_info.get("config"), "model")
    why = (f" The model settings differ: {'; '.join(diffs[:6])}." if diffs else "")
    raise CheckpointMismatchError(
        f"checkpoint {path} does not fit this model: {', '.join(parts)}.{why} Use the model "
        "settings (experiment) the checkpoint was trained with, or start a new run without "
        "ckpt_path")


def check_checkpoint(path: str, run_info: dict, module=None) -> dict:
    """The checkpoint's run info, after checking it was made from the same data caches and, when
    `module` is given, that its weights fit that module."""
    ckpt = load_checkpoint(path)
    info = ckpt.get("mfp")
    if module is not None:
        check_model(path, ckpt, module, info, run_info)
    if info is None:
        return {}
    saved, now = info.get("cache_keys", {}), run_info.get("cache_keys", {})
    for split in [s for s in saved if s in now]:  # train first: the split that matters most
        if saved[split] != now[split]:
            raise CheckpointMismatchError(
                f"checkpoint {path} was trained on a different '{split}' cache (key "
                f"{saved[split][:16]}) than this run's data (key {now[split][:16]}): the data "
                "config or its input files changed. Use the same data settings as that run, or "
                "start a new run without ckpt_path")
    return info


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
        from mfp import viz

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
