"""Checkpoint IO: safe loading, the checks that decide whether a run can use a checkpoint,
atomic writes, and loading a network's weights.

Every checkpoint carries, under `checkpoint["mfp"]` (written by `mfp.callbacks.RunInfo`), the
composed config, the git revision, the input spec of its data (what shapes the scenes: source,
reader version, timing, neighbour and heading rules, modes), the cache keys of its data, the
patch loss's scale and the wandb run id. `check_checkpoint` says what a run may do with it:
evaluate, predict, plot, bench or export on any data with the same input spec and the same
model settings; resume training only on the same train and val data (cache keys, which follow
the files' content, not their location). Checkpoints are read with `weights_only=True` (no
pickled code runs); besides the weights they carry every RNG state and the training order's
position (see `TrajectoryLitModule.on_save_checkpoint` and `TrajectoryDataModule.state_dict`).
"""

from __future__ import annotations

import inspect
import logging
import os
from pathlib import Path

import hydra
import torch
import yaml
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, OmegaConf
from torch import nn

log = logging.getLogger(__name__)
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


def saved_config(ckpt: dict, path: str | os.PathLike, fix: str = "") -> DictConfig:
    """The composed run config that `mfp.run` stores in its checkpoints
    (`checkpoint['mfp']['config']`); a checkpoint without one is a CheckpointMismatchError
    naming the file, with `fix` (what the caller can do instead) appended."""
    saved = (ckpt.get("mfp") or {}).get("config") if isinstance(ckpt, dict) else None
    if not saved:
        raise CheckpointMismatchError(
            f"checkpoint {path} carries no run config (checkpoint['mfp']['config']): only "
            f"checkpoints written by `python -m mfp.run` can be rebuilt from the file alone{fix}")
    return OmegaConf.create(yaml.safe_load(saved))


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


def _section(config_yaml: str | None, section: str):
    node = yaml.safe_load(config_yaml or "") or {}
    for part in section.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def _constructor_defaults(node) -> dict:
    """The keyword defaults of the class a config node instantiates (`_target_`), {} where it
    cannot be imported or inspected."""
    target = node.get("_target_") if isinstance(node, dict) else None
    if not isinstance(target, str):
        return {}
    try:
        cls = hydra.utils.get_class(target)
        params = inspect.signature(cls).parameters.values()
    except (ImportError, AttributeError, ValueError, TypeError, hydra.errors.HydraException):
        return {}
    return {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}


def _config_differences(saved_yaml: str | None, now_yaml: str | None, section: str,
                        ignore: tuple[str, ...] = ()) -> list[str]:
    """`key: saved -> now` for the leaves of `section` (dotted, e.g. `model.net`) that differ
    between two composed configs, leaving out the leaves named in `ignore`. A key the
    checkpoint's config lacks (an option added after it was trained) counts as the value its
    class's constructor defaults to, which is how that checkpoint was built: new options are
    off by default, so a checkpoint from before one keeps fitting the model until the option
    is set."""
    try:
        saved, now = _section(saved_yaml, section), _section(now_yaml, section)
    except (yaml.YAMLError, AttributeError):
        return []
    defaults = {f"{section}.{k}": v for k, v in _constructor_defaults(now).items()}

    def leaves(d, prefix):
        if isinstance(d, dict):
            for k, v in d.items():
                yield from leaves(v, f"{prefix}.{k}")
        else:
            yield prefix, d

    a, b = dict(leaves(saved, section)), dict(leaves(now, section))
    for k in set(b) - set(a):
        if k in defaults:
            a[k] = defaults[k]
    return [f"{k}: {a.get(k, '<unset>')} in the checkpoint, {b.get(k, '<unset>')} now"
            for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and k.rsplit(".", 1)[-1] not in ignore]


def _mismatch(path, parts: list[str], saved_config: str | None = None,
              config: str | None = None) -> CheckpointMismatchError:
    diffs = _config_differences(saved_config, config, "model")
    why = f" The model settings differ: {'; '.join(diffs[:6])}." if diffs else ""
    return CheckpointMismatchError(
        f"checkpoint {path} does not fit this model: {', '.join(parts)}.{why} Use the model "
        "settings (experiment) the checkpoint was trained with, or start a new run without "
        "ckpt_path")


def load_weights(net: nn.Module, ckpt_path: str | os.PathLike, ckpt: dict | None = None) -> None:
    """Load the network weights of `ckpt_path` (a Lightning checkpoint or a bare state_dict)
    into `net`; weights that do not fit raise CheckpointMismatchError naming the file. `ckpt`:
    the file's contents where the caller has already read them."""
    ckpt = load_checkpoint(ckpt_path) if ckpt is None else ckpt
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


# The settings behind each entry of a data module's input spec: what to set so that the data
# reads into scenes like those the checkpoint was trained on.
INPUT_SETTINGS = {
    "source": "data=<the data set it was trained on>",
    "reader_version": "a checkpoint trained with this version of the reader (retrain)",
    "dt": "the data set's timing (data=...)", "t_hist": "the data set's timing (data=...)",
    "t_fut": "the data set's timing (data=...)", "radius": "data.source.radius",
    "max_neighbors": "data.source.max_neighbors", "min_target_hist": "data.source.min_target_hist",
    "heading_min_dist": "data.source.heading_min_dist", "num_modes": "data.num_modes",
}
# Model settings that change neither the weights' meaning nor the outputs at inference:
# dropout, and the memory setting that runs the agent encoders in chunks
INFERENCE_NEUTRAL = ("dropout", "chunk_rows")


def saved_input_spec(info: dict) -> dict | None:
    """The input spec a checkpoint was trained with: recorded in it, or, for a checkpoint that
    predates the record, derived from its stored config (the source is built, nothing read)."""
    if isinstance(info.get("inputs"), dict):
        return dict(info["inputs"])
    try:
        cfg = OmegaConf.create(yaml.safe_load(info.get("config") or ""))
        source = hydra.utils.instantiate(cfg.data.source)
        num_modes = cfg.data.get("num_modes") or max(cfg.data.ks)
    except Exception:  # noqa: BLE001 - a config this version cannot build: nothing to compare
        return None
    return {**source.input_spec(), "num_modes": int(num_modes)}


def input_differences(saved: dict | None, now: dict | None) -> list[str]:
    """`key: saved in the checkpoint, now here (set ...)` for every input-spec entry that differs."""
    if not saved or not now:
        return []
    return [f"{k}: {saved.get(k)} in the checkpoint, {now.get(k)} now "
            f"(set {INPUT_SETTINGS.get(k, k)})"
            for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]


def check_checkpoint(path: str, run_info: dict, module: nn.Module | None = None, *,
                     resume: bool = False, policy: str = "error", ckpt: dict | None = None) -> dict:
    """The checkpoint's run info, after checking that this run can use it.

    Every task: the weights fit `module` (when given), the model settings are those it was
    trained with (all but `INFERENCE_NEUTRAL`), and this run's data reads into the same kind of
    scenes (`input_spec`: source, reader version, timing, neighbour and heading rules, modes);
    a difference is an error naming the key, both values and the setting to change. Other data
    (another folder, another split) is one log line: evaluating a checkpoint on new data is what
    it is for. Resuming training (`resume`) also needs the same train and val data, judged by
    their cache keys (content, not location); `policy="warn"` (`ckpt_check=warn`) makes that a
    warning. `ckpt`: the file's contents where the caller has already read them.
    """
    ckpt = load_checkpoint(path) if ckpt is None else ckpt
    info = ckpt.get("mfp") if isinstance(ckpt, dict) else None
    if module is not None:
        check_model(path, ckpt, module, info, run_info)
    if not info:
        return {}
    problems = input_differences(saved_input_spec(info), run_info.get("inputs"))
    model = _config_differences(info.get("config"), run_info.get("config"), "model.net",
                                ignore=INFERENCE_NEUTRAL)
    if problems or model:
        parts = ([f"its inputs differ from this run's data: {'; '.join(problems)}"] if problems
                 else []) + ([f"the model settings differ: {'; '.join(model)}"] if model else [])
        raise CheckpointMismatchError(
            f"checkpoint {path} cannot be used on this run: {'. '.join(parts)}. Use the settings "
            "it was trained with, or start a new run without ckpt_path")
    saved, now = info.get("cache_keys") or {}, run_info.get("cache_keys") or {}
    if resume:
        other = [s for s in ("train", "val") if s in saved and s in now and saved[s] != now[s]]
        if other:
            msg = (f"checkpoint {path} was trained on different {' and '.join(other)} data (cache "
                   + ", ".join(f"{s} {saved[s][:12]} there, {now[s][:12]} here" for s in other)
                   + "): the data's files or settings changed since")
            if policy != "warn":
                raise CheckpointMismatchError(
                    f"{msg}. Resume with the same data, start a new run without ckpt_path, or "
                    "set ckpt_check=warn to resume on this data anyway")
            log.warning("%s; resuming anyway (ckpt_check=warn)", msg)
    elif not (common := [s for s in saved if s in now]) or any(saved[s] != now[s] for s in common):
        log.info("checkpoint %s was trained on other data than this run's (%s); using it on this "
                 "run's data", path, ", ".join(sorted(saved)))
    return info
