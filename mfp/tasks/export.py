"""`task=export`: the composed config -> mfp.build -> mfp.export (the formats of
`export.formats`, each checked against eager PyTorch within `export.atol` on real scenes of
`bench.scenes`)."""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from mfp.export import run_export
from mfp.record import RunRecord
from mfp.tasks.bench import bench_scenes, build_for_bench

log = logging.getLogger(__name__)


def run(cfg: DictConfig, out: Path, record: RunRecord) -> None:
    datamodule, net = build_for_bench(cfg, out, record)
    record.report = str(out / "export.json")  # written also when a file fails its parity check
    run_export(net, bench_scenes(cfg, datamodule), OmegaConf.to_container(cfg.export, resolve=True),
               out)
    log.info("export.json written to %s", record.report)
