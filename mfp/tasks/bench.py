"""`task=bench`: the composed config -> mfp.build -> the latency protocol of mfp.bench.

The timed network is built from the composed config (any experiment), with the weights of
`ckpt_path` when given (random weights otherwise: latency does not depend on them), and timed on
`bench.scenes.num_scenes` real scenes of the configured data set's `bench.scenes.split`. Other
networks are timed beside it, eager, with random weights, on the same scenes:

- `bench.compare=[attention_dense, ...]`: experiment overlays of conf/experiment/, composed by
  Hydra. What an overlay changes in the network (`model.net`, against the composed defaults) is
  applied to this run's network, so `model.net.hidden=32 bench.compare=[attention_dense]` times
  dense attention at width 32; an overlay that swaps the network class (`baseline_cv`) brings
  its whole network config. The rest of an overlay (data, trainer) does not apply: every
  network is timed on the same scenes.
- `+bench.variants={name: {net overrides}}`: network settings that no overlay names.
"""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
from omegaconf import DictConfig, OmegaConf
from torch import nn

from mfp import build
from mfp.bench import run_bench
from mfp.checkpoints import resolve_checkpoint
from mfp.data.batch import Scene
from mfp.data.datamodule import TrajectoryDataModule
from mfp.record import RunRecord
from mfp.tasks.session import git_revision

log = logging.getLogger(__name__)
SPLITS = ("train", "val", "test")


def bench_scenes(cfg: DictConfig, datamodule: TrajectoryDataModule) -> list[Scene]:
    """The first `bench.scenes.num_scenes` scenes of the data set's `bench.scenes.split` (only
    that split's cache is built)."""
    split = str(cfg.bench.scenes.split)
    if split not in SPLITS:
        raise ValueError(f"bench.scenes.split={split!r}: use one of {', '.join(SPLITS)}")
    ds = datamodule.dataset(split)
    return [ds[i] for i in range(min(len(ds), int(cfg.bench.scenes.num_scenes)))]


def build_for_bench(cfg: DictConfig, out: Path,
                    record: RunRecord) -> tuple[TrajectoryDataModule, nn.Module]:
    """The seeded data module and network of `cfg`, with `ckpt_path`'s weights if given (named
    in `record`, with the revision and the parameter count)."""
    L.seed_everything(cfg.seed, workers=True)
    datamodule = build.build_datamodule(cfg)
    net = build.build_net(cfg, datamodule)
    record.checkpoint = resolve_checkpoint(cfg.get("ckpt_path"), out)
    if record.checkpoint is not None:
        build.load_weights(net, record.checkpoint)
    record.git_revision = git_revision()
    record.parameters = sum(p.numel() for p in net.parameters())
    return datamodule, net.eval()


def _changes(overlay: dict, base: dict) -> dict:
    """The entries of `overlay` that differ from `base`, nested dicts compared key by key."""
    out = {}
    for key, value in overlay.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            if sub := _changes(value, base[key]):
                out[key] = sub
        elif key not in base or base[key] != value:
            out[key] = value
    return out


def compared_net_configs(cfg: DictConfig) -> dict[str, DictConfig]:
    """`model.net` of this run with each overlay of `bench.compare` applied (module docstring)."""
    names = [str(n) for n in cfg.bench.compare]
    if not names:
        return {}
    defaults = OmegaConf.to_container(build.compose_config([]).model.net, resolve=True)
    out = {}
    for name in names:
        overlay = build.compose_config([f"+experiment={name}"]).model.net
        if overlay._target_ != cfg.model.net._target_:
            out[name] = overlay
            continue
        changes = _changes(OmegaConf.to_container(overlay, resolve=True), defaults)
        out[name] = OmegaConf.merge(cfg.model.net, changes)
    return out


def other_nets(cfg: DictConfig, datamodule: TrajectoryDataModule) -> dict[str, nn.Module]:
    """The networks timed beside the main one: `bench.compare`, then `bench.variants`."""
    net_cfgs = compared_net_configs(cfg)
    for name, overrides in (cfg.bench.get("variants") or {}).items():
        if str(name) in net_cfgs:
            raise ValueError(f"bench.variants.{name} is also in bench.compare: rename one")
        net_cfgs[str(name)] = OmegaConf.merge(cfg.model.net, overrides)
    nets = {}
    for name, net_cfg in net_cfgs.items():
        variant = cfg.copy()
        OmegaConf.set_struct(variant, False)
        variant.model.net = net_cfg
        nets[name] = build.build_net(variant, datamodule)
    return nets


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    datamodule, net = build_for_bench(cfg, out, record)
    bench_cfg = OmegaConf.to_container(cfg.bench, resolve=True)
    for key in ("variants", "compare", "scenes"):  # consumed here, not by the protocol
        bench_cfg.pop(key, None)
    if bench_cfg["train_dt"] is None:  # the data set's step, for the loss's velocity term
        bench_cfg["train_dt"] = datamodule.timing.dt
    run_bench(net, bench_scenes(cfg, datamodule), bench_cfg, out,
              others=other_nets(cfg, datamodule),
              meta={"checkpoint": record.checkpoint, "experiment": cfg.run_name})
    record.report = str(out / "bench.json")
    log.info("bench.json written to %s", record.report)
