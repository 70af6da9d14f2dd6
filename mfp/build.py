"""The only builders: config, data module, network, training module, callbacks, loggers, trainer.

Every entry point goes through these: `python -m mfp.run` (Hydra's `@hydra.main`), the tasks in
`mfp.tasks`, `benchmarks/*.py`, `experiments/` and the tests (`compose_config` composes the real
`conf/` tree where there is no `@hydra.main`). So a network is built one way whatever the caller,
from defaults that live once, in `conf/`.
"""

from __future__ import annotations

import inspect
import os
import uuid
from collections.abc import Sequence
from pathlib import Path

import hydra
import lightning as L
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf, open_dict
from torch import nn

from mfp.callbacks import RunInfo
from mfp.checkpoints import AtomicCheckpointIO, load_weights
from mfp.config import validate  # importing mfp.config registers the schemas
from mfp.data.corruption import Corruption
from mfp.data.datamodule import TrajectoryDataModule
from mfp.loggers import ResumableCSVLogger

__all__ = ["CONF_DIR", "compose_config", "build_datamodule", "build_net", "build_module",
           "build_callbacks", "build_loggers", "build_trainer", "load_weights"]

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


def compose_config(overrides: Sequence[str] = (), config_name: str = "config") -> DictConfig:
    """The config `python -m mfp.run OVERRIDES` would run with, composed from `conf/`.

    `paths.output_dir` is the run directory Hydra would have made (`hydra.run.dir`) unless an
    override sets it; the `hydra` node itself is dropped, as a task never sees it. Values out of
    range raise `mfp.config.ConfigError` (see `mfp.config.validate`).
    """
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=list(overrides),
                          return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(cfg.hydra.run.dir)
        HydraConfig().set_config(cfg)  # resolves `${hydra:...}` as in a real run
        if "paths" in cfg:
            cfg.paths.output_dir = str(cfg.paths.output_dir)
        del cfg["hydra"]
    validate(cfg)
    return cfg


def build_corruption(cfg: DictConfig, dt: float) -> Corruption | None:
    """`eval.corruption` as the evaluation loaders' collate, or None when it is off."""
    spec = (cfg.get("eval") or {}).get("corruption")
    if not spec:
        return None
    corruption = Corruption(dt=dt, **OmegaConf.to_container(spec, resolve=True))
    return corruption if corruption.active else None


def build_datamodule(cfg: DictConfig, roles: Sequence[str] | None = None) -> TrajectoryDataModule:
    """`cfg.data` instantiated (not yet prepared or set up), with `eval.corruption` on its
    evaluation loaders, serving only `roles` (train / val / test / predict; None: all)."""
    source = hydra.utils.instantiate(cfg.data.source)
    return hydra.utils.instantiate(cfg.data, source=source, roles=roles,
                                   corruption=build_corruption(cfg, source.timing.dt))


def _accepted(target: str, values: dict) -> dict:
    """The subset of `values` that the class named by `target` accepts as keyword arguments."""
    cls = hydra.utils.get_class(target)
    params = inspect.signature(cls.__init__).parameters
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return values
    return {k: v for k, v in values.items() if k in params}


def build_net(cfg: DictConfig, datamodule: TrajectoryDataModule) -> nn.Module:
    """`cfg.model.net` instantiated, with the data set's timing and mode count filled in.

    T_h and T_f always come from the data (a network of other lengths could not read its
    batches); K and dt only where the net config leaves them out.
    """
    net_cfg = OmegaConf.to_container(cfg.model.net, resolve=True, enum_to_str=True)
    tm = datamodule.timing
    data_args = {"t_h": tm.t_hist, "t_f": tm.t_fut, "num_modes": datamodule.num_modes, "dt": tm.dt}
    net_cfg.update({k: v for k, v in _accepted(net_cfg["_target_"], data_args).items()
                    if k not in net_cfg or k in ("t_h", "t_f")})
    return hydra.utils.instantiate(net_cfg)


def build_module(cfg: DictConfig, datamodule: TrajectoryDataModule, net: nn.Module,
                 loss_scale: Sequence[float] | None = None):
    """The training module of `cfg.model` around `net`, with its loss. `scale: auto` is the
    training split's future std (the data module set up for fit), else `loss_scale` (what a
    checkpoint recorded of its training data), else unit."""
    loss_cfg = OmegaConf.to_container(cfg.model.loss, resolve=True)
    if loss_cfg.get("scale") == "auto":
        train = datamodule.datasets.get("train")
        std = train.future_std() if train is not None else None
        std = std if std is not None else loss_scale
        loss_cfg["scale"] = [float(v) for v in std] if std is not None else [1.0, 1.0]
    if loss_cfg.get("dt") is None:  # absent or null: the data set's step
        loss_cfg["dt"] = datamodule.timing.dt
    loss = hydra.utils.instantiate(loss_cfg)
    module_cfg = OmegaConf.to_container(cfg.model, resolve=True, enum_to_str=True)
    module_cfg.pop("net"), module_cfg.pop("loss")
    cls = hydra.utils.get_class(module_cfg.pop("_target_"))
    return cls(net=net, loss=loss, convention=datamodule.convention, ks=list(datamodule.ks),
               window_metrics=datamodule.window_metrics,
               skip_nonfinite=bool(cfg.trainer.get("skip_nonfinite", False)), **module_cfg)


def build_callbacks(cfg: DictConfig, run_info: dict) -> list[L.Callback]:
    """`cfg.callbacks` instantiated (null entries left out), plus `RunInfo(run_info)`."""
    callbacks = [hydra.utils.instantiate(c) for c in (cfg.get("callbacks") or {}).values()
                 if c is not None and "_target_" in c]
    callbacks.append(RunInfo(run_info))
    return callbacks


def build_loggers(cfg: DictConfig, out: Path, resume_id: str | None = None,
                  resume_step: int | None = None) -> list:
    """`cfg.logger` instantiated. Resuming from a checkpoint at global step `resume_step`, the
    run's history continues: wandb resumes `resume_id` (the checkpoint's; otherwise one id per
    run directory), the CSV log keeps its rows up to that step, TensorBoard purges the events
    logged after it."""
    loggers = []
    for name, lg in (cfg.get("logger") or {}).items():
        if lg is None or "_target_" not in lg:
            continue
        kwargs: dict = {}
        cls = hydra.utils.get_class(lg["_target_"])
        if name == "wandb":
            kwargs["id"] = lg.get("id") or resume_id or _wandb_id(out)
            kwargs["resume"] = "allow"
        elif issubclass(cls, ResumableCSVLogger):
            kwargs["resume_step"] = resume_step
        elif issubclass(cls, TensorBoardLogger) and resume_step is not None:
            kwargs["purge_step"] = int(resume_step) + 1
        loggers.append(hydra.utils.instantiate(lg, **kwargs))
    return loggers


def _wandb_id(out: Path) -> str:
    """A unique run id per job, remembered in the run directory so a resume reuses it.

    Every DDP rank builds its loggers, so several processes may ask at once: the id is written
    to a file of its own and hard-linked into place, which succeeds for exactly one of them
    with the whole id in it; the others read that one."""
    path = out / "wandb_id.txt"
    if path.exists():
        return path.read_text().strip()
    out.mkdir(parents=True, exist_ok=True)
    run_id = uuid.uuid4().hex[:12]
    mine = out / f".wandb_id.{run_id}"
    mine.write_text(run_id)
    try:
        os.link(mine, path)
    except FileExistsError:
        run_id = path.read_text().strip()
    finally:
        mine.unlink()
    return run_id


def build_trainer(cfg: DictConfig, callbacks: list, loggers: list) -> L.Trainer:
    """`cfg.trainer` instantiated, writing checkpoints atomically unless a plugin says otherwise."""
    trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    trainer_cfg.pop("skip_nonfinite", None)  # mfp's own key, read by build_module
    plugins = list(trainer_cfg.pop("plugins", None) or [])
    if not any("CheckpointIO" in str(p) for p in plugins):
        plugins.append(AtomicCheckpointIO())  # a kill never leaves a half-written last.ckpt
    return hydra.utils.instantiate(trainer_cfg, callbacks=callbacks, logger=loggers or False,
                                   plugins=plugins)
