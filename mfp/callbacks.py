"""Run provenance in checkpoints, and the check that refuses to resume against other data.

Every checkpoint carries, under `checkpoint["mfp"]`, the composed config, the git revision, the
cache keys of the data it was trained on and the wandb run id. Resuming (`ckpt_path=last`) or
evaluating checks those keys against the current data and refuses, naming both keys, when the
checkpoint was made from a different cache (another preprocessing config or other input files).
"""

from __future__ import annotations

import lightning as L
import torch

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


def check_checkpoint(path: str, run_info: dict) -> dict:
    """The checkpoint's run info, after checking it was made from the same data caches."""
    ckpt = load_checkpoint(path)
    info = ckpt.get("mfp")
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
