"""The set-up train, eval, predict and plot share: data, network, module, checkpoint, trainer.

`session(cfg, out, record, stage)` seeds, builds everything from config (mfp.build), checks the
checkpoint `ckpt_path` names against this run's data and model, fills the run record's
provenance (git revision, parameter counts, data, cache keys) and closes the loggers at the end,
whatever the task did, so the next multirun job starts a fresh dashboard run.
"""

from __future__ import annotations

import dataclasses
import logging
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import lightning as L
from omegaconf import DictConfig, OmegaConf
from torch import nn

from mfp import build
from mfp.checkpoints import check_checkpoint, load_checkpoint, resolve_checkpoint
from mfp.config import ConfigError
from mfp.data.datamodule import TrajectoryDataModule
from mfp.lit import TrajectoryLitModule
from mfp.losses import TrajectoryLoss
from mfp.model.frequency import MoEFrequencyFilter
from mfp.record import DataInfo, RunRecord

log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[2]


def git_revision() -> str:
    """`<sha>` or `<sha>-dirty` of the repository holding this package, or 'unknown'."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@dataclass
class Session:
    """What a task runs with; `ckpt` is the resolved `ckpt_path` (None: none given) and `saved`
    its contents, read once ({} without one)."""

    datamodule: TrajectoryDataModule
    module: TrajectoryLitModule
    trainer: L.Trainer
    ckpt: str | None
    saved: dict

    @property
    def net(self) -> nn.Module:
        return self.module.net

    def fit_kwargs(self) -> dict:
        """`ckpt_path=` for trainer.validate/test/predict when a checkpoint was given."""
        return {"ckpt_path": self.ckpt} if self.ckpt else {}


def require_checkpoint(task: str, session: Session) -> None:
    """A trained model's task needs `ckpt_path` (parameter-free baselines run without)."""
    if session.module.trainable and session.ckpt is None:
        raise ConfigError(f"task={task} needs ckpt_path=<checkpoint> for a trained model (only "
                         "parameter-free baselines such as model=cv run without; random "
                         "weights would be evaluated otherwise)")


def _record_provenance(record: RunRecord, datamodule: TrajectoryDataModule, net: nn.Module,
                       run_info: dict) -> None:
    record.git_revision = run_info["git_revision"]
    record.parameters = sum(p.numel() for p in net.parameters())
    record.trainable_parameters = sum(p.numel() for p in net.parameters() if p.requires_grad)
    record.filter_experts = next((int(m.num_experts) for m in net.modules()
                                  if isinstance(m, MoEFrequencyFilter)), None)
    record.data = DataInfo(source=datamodule.source.name, convention=datamodule.convention,
                           ks=list(datamodule.ks), timing=dataclasses.asdict(datamodule.timing))
    record.cache_keys = dict(run_info["cache_keys"])


@contextmanager
def session(cfg: DictConfig, out: Path, record: RunRecord, stage: str | None,
            roles: Sequence[str] | None = None) -> Iterator[Session]:
    """Build the run's objects and close its loggers afterwards. Only the data of `roles`
    (train / val / test / predict; None: all) is read and cached, set up for `stage`."""
    ckpt = resolve_checkpoint(cfg.get("ckpt_path"), out)  # a wrong path fails before any work
    saved = load_checkpoint(ckpt) if ckpt is not None else {}  # ... and so does a damaged file
    saved_info = saved.get("mfp") or {}
    L.seed_everything(cfg.seed, workers=True)
    datamodule = build.build_datamodule(cfg, roles=roles)
    if datamodule.corruption is not None:
        record.corruption = OmegaConf.to_container(cfg.eval.corruption, resolve=True)
    datamodule.prepare_data()
    datamodule.setup(stage)
    net = build.build_net(cfg, datamodule)
    module = build.build_module(cfg, datamodule, net, loss_scale=saved_info.get("loss_scale"))
    scale = module.loss_fn.scale if isinstance(module.loss_fn, TrajectoryLoss) else None
    run_info = {"config": OmegaConf.to_yaml(cfg, resolve=True), "git_revision": git_revision(),
                "cache_keys": datamodule.cache_keys(), "run_name": cfg.run_name,
                "inputs": datamodule.input_spec(),
                "loss_scale": None if scale is None else [float(v) for v in scale]}
    _record_provenance(record, datamodule, net, run_info)
    resume_info = {}
    if ckpt is not None:
        resume_info = check_checkpoint(ckpt, run_info, module, resume=stage == "fit",
                                       policy=str(cfg.get("ckpt_check") or "error"), ckpt=saved)
    resume_step = int(saved.get("global_step", 0)) if ckpt is not None and stage == "fit" else None
    loggers = build.build_loggers(cfg, out, resume_info.get("wandb_id"), resume_step)
    try:
        trainer = build.build_trainer(cfg, build.build_callbacks(cfg, run_info), loggers)
        yield Session(datamodule=datamodule, module=module, trainer=trainer, ckpt=ckpt,
                      saved=saved)
    finally:
        finish_loggers(loggers)


def finish_loggers(loggers: list) -> None:
    """Close each dashboard run so the next multirun job starts a fresh one."""
    for lg in loggers:
        if type(lg).__name__ == "WandbLogger":
            try:
                import wandb  # only when a wandb logger was configured: a slow import

                wandb.finish()
            except Exception as err:  # noqa: BLE001 - never lose metrics.json to a logger
                log.warning("wandb.finish failed: %s", err)
        else:
            try:
                lg.finalize("success")
            except Exception as err:  # noqa: BLE001
                log.warning("closing logger %s failed: %s", type(lg).__name__, err)
