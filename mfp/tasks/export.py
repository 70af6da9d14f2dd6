"""`task=export`: wire the composed config to mfp.export (formats of `export.formats`, each
checked against eager PyTorch within `export.atol`)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from mfp.export import run_export
from mfp.record import RunRecord
from mfp.tasks.bench import build_for_bench, scenes


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    datamodule, net, ckpt = build_for_bench(cfg)
    record.checkpoint = ckpt
    export_cfg = OmegaConf.to_container(cfg.get("export") or {}, resolve=True)
    report = run_export(net, scenes(cfg, datamodule), export_cfg, out)
    print(report)
    record.report = str(out / "export.json")
