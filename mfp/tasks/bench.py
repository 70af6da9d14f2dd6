"""`task=bench`: wire the composed config to mfp.bench.

Builds the network from the composed config (any experiment), loads the weights of `ckpt_path`
when given (random weights otherwise: latency does not depend on them), and takes real scenes
from the configured data set's `bench.scenes.split`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from mfp import build
from mfp.bench import run_bench
from mfp.record import RunRecord

log = logging.getLogger(__name__)


def scenes(cfg: DictConfig, datamodule) -> list:
    """`bench.scenes.num_scenes` scenes of the configured data set's `bench.scenes.split`."""
    scene_cfg = (cfg.get("bench") or {}).get("scenes") or {}
    split = scene_cfg.get("split", "val")
    role = {"val": "val", "train": "train", "test": "test"}.get(split, "val")
    ds = datamodule.dataset(role)
    n = min(len(ds), int(scene_cfg.get("num_scenes", 512)))
    return [ds[i] for i in range(n)]


def build_for_bench(cfg: DictConfig):
    """Seeded data module (set up) and network of `cfg`, with `ckpt_path`'s weights if given."""
    L.seed_everything(cfg.seed, workers=True)
    datamodule = build.build_datamodule(cfg)
    datamodule.prepare_data()
    datamodule.setup(None)
    net = build.build_net(cfg, datamodule)
    ckpt = cfg.get("ckpt_path")
    if ckpt:
        build.load_weights(net, str(ckpt))
    return datamodule, net, (str(ckpt) if ckpt else None)


def _variants(cfg: DictConfig, datamodule) -> dict[str, torch.nn.Module]:
    """Extra networks timed beside the main one: `bench.variants: {name: {net overrides}}`."""
    out = {}
    for name, overrides in ((cfg.get("bench") or {}).get("variants") or {}).items():
        variant = cfg.copy()
        OmegaConf.set_struct(variant, False)
        variant.model.net = OmegaConf.merge(variant.model.net, overrides)
        out[str(name)] = build.build_net(variant, datamodule)
    return out


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    datamodule, net, ckpt = build_for_bench(cfg)
    record.checkpoint = ckpt
    bench_cfg = OmegaConf.to_container(cfg.get("bench") or {}, resolve=True)
    bench_cfg.pop("variants", None)
    bench_cfg.setdefault("train_dt", datamodule.timing.dt)
    run_bench(net, scenes(cfg, datamodule), bench_cfg, out, others=_variants(cfg, datamodule),
              meta={"checkpoint": ckpt, "experiment": cfg.run_name})
    record.report = str(out / "bench.json")
    log.info("bench.json written to %s", record.report)
