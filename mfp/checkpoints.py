"""Checkpoint IO: safe loading, the checks that refuse a checkpoint of other data or another
model, atomic writes, and loading a network's weights.

Every checkpoint carries, under `checkpoint["mfp"]` (written by `mfp.callbacks.RunInfo`), the
composed config, the git revision, the cache keys of the data it was trained on and the wandb
run id. Resuming (`ckpt_path=last`) or evaluating checks those keys against the current data and
refuses, naming both keys, when the checkpoint was made from a different cache (another
preprocessing config or other input files), and refuses weights that do not fit the configured
model, naming the parameters and the model settings that differ. Checkpoints are read with
`weights_only=True` (no pickled code runs); besides the weights they carry every RNG state and
the training order's position (see `TrajectoryLitModule.on_save_checkpoint` and
`TrajectoryDataModule.state_dict`).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import yaml
from lightning.pytorch.plugins.io import TorchCheckpointIO
from torch import nn

NET_PREFIX = "net."  # the network's weights inside a TrajectoryLitModule's state_dict


class CheckpointMismatchError(RuntimeError):
    """A checkpoint that cannot be read, or does not belong to this run's data or model."""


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


def resolve_checkpoint(ckpt: str | os.PathLike | None, run_dir: Path) -> str | None:
    """The checkpoint file `ckpt_path` names: `last` is the last.ckpt of `run_dir` (resume)."""
    if ckpt in (None, ""):
        return None
    if str(ckpt) == "last":
        path = run_dir / "checkpoints" / "last.ckpt"
        if not path.exists():
            raise FileNotFoundError(
                f"ckpt_path=last but {path} does not exist: resume needs the interrupted run's "
                "directory, e.g. `hydra.run.dir=<that run dir> ckpt_path=last`")
        return str(path)
    if not Path(ckpt).exists():
        raise FileNotFoundError(f"ckpt_path={ckpt} does not exist: give the path of a .ckpt "
                                "file (a run's checkpoints/last.ckpt or its best epoch_*.ckpt)")
    return str(ckpt)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load a checkpoint safely (`weights_only=True`); a damaged file gives a clear error."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - a truncated or foreign file
        raise CheckpointMismatchError(
            f"cannot read checkpoint {path}: {type(err).__name__}: {err}. The file is damaged or "
            "not a Lightning checkpoint; pick another (e.g. the run's last.ckpt)") from err


def net_state_dict(ckpt: dict) -> dict:
    """The network's weights of a Lightning checkpoint (`net.` keys) or of a bare state_dict."""
    state = ckpt.get("state_dict", ckpt)
    if any(k.startswith(NET_PREFIX) for k in state):
        return {k[len(NET_PREFIX):]: v for k, v in state.items() if k.startswith(NET_PREFIX)}
    return dict(state)


def _weight_problems(state: dict, own: dict) -> list[str]:
    """What keeps `state` from loading into a module whose state_dict is `own` (empty: fits)."""
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} in the checkpoint, {tuple(v.shape)} here"
              for k, v in own.items() if k in state and hasattr(state[k], "shape")
              and tuple(state[k].shape) != tuple(v.shape)]
    parts = []
    if shapes:
        parts.append(f"{len(shapes)} weights differ in shape ({'; '.join(shapes[:3])})")
    if missing:
        parts.append(f"{len(missing)} weights of this model are missing (first {missing[:3]})")
    if unexpected:
        parts.append(f"{len(unexpected)} weights are not in this model (first {unexpected[:3]})")
    return parts


def _config_differences(saved_yaml: str | None, now_yaml: str | None, section: str) -> list[str]:
    """`key: saved -> now` for the leaves of `section` that differ between two composed configs."""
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


def _mismatch(path, parts: list[str], saved_config: str | None = None,
              config: str | None = None) -> CheckpointMismatchError:
    diffs = _config_differences(saved_config, config, "model")
    why = f" The model settings differ: {'; '.join(diffs[:6])}." if diffs else ""
    return CheckpointMismatchError(
        f"checkpoint {path} does not fit this model: {', '.join(parts)}.{why} Use the model "
        "settings (experiment) the checkpoint was trained with, or start a new run without "
        "ckpt_path")


def load_weights(net: nn.Module, ckpt_path: str | os.PathLike) -> None:
    """Load the network weights of `ckpt_path` (a Lightning checkpoint or a bare state_dict)
    into `net`; weights that do not fit raise CheckpointMismatchError naming the file."""
    ckpt = load_checkpoint(ckpt_path)
    if not isinstance(ckpt, dict):
        raise CheckpointMismatchError(f"checkpoint {ckpt_path} holds a {type(ckpt).__name__}, "
                                      "not a state_dict: it is not a checkpoint of an mfp model")
    state = net_state_dict(ckpt)
    parts = _weight_problems(state, net.state_dict())
    if parts:
        saved = (ckpt.get("mfp") or {}).get("config")
        raise _mismatch(ckpt_path, parts, saved)
    net.load_state_dict(state)


def check_model(path: str, ckpt: dict, module: nn.Module, info: dict | None,
                run_info: dict) -> None:
    """Refuse a checkpoint whose weights do not fit `module`, naming the parameters (and the
    model settings that differ, when the checkpoint carries its config)."""
    state = ckpt.get("state_dict")
    if not isinstance(state, dict):
        raise CheckpointMismatchError(f"checkpoint {path} holds no state_dict: it is not a "
                                      "Lightning checkpoint of an mfp model")
    parts = _weight_problems(state, module.state_dict())
    if parts:
        raise _mismatch(path, parts, (info or {}).get("config"), run_info.get("config"))


def check_checkpoint(path: str, run_info: dict, module: nn.Module | None = None) -> dict:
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
