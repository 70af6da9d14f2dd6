"""A resumed run (`ckpt_path=last`) keeps its history: the CSV log holds every epoch once, the
TensorBoard events continue in the same directory, wandb continues the same run id."""

from __future__ import annotations

import csv
from collections import Counter

import torch

from mfp.run import run


def _rows(path) -> list[tuple]:
    with open(path, newline="") as f:
        return [(int(float(r["step"])), k) for r in csv.DictReader(f)
                for k, v in r.items() if v not in ("", None) and k not in ("step", "epoch")]


def test_resume_continues_every_log_of_the_run(compose_cfg, tmp_path):
    out = tmp_path / "run"
    loggers = ["logger=many", "logger.wandb.offline=true"]
    run(compose_cfg(["trainer.max_epochs=1", *loggers], output=out))
    first_rows = _rows(out / "csv" / "metrics.csv")
    run_id = (out / "wandb_id.txt").read_text().strip()
    run(compose_cfg(["trainer.max_epochs=2", "ckpt_path=last", *loggers], output=out))

    rows = _rows(out / "csv" / "metrics.csv")
    assert set(first_rows) <= set(rows), "rows of the first session were lost"
    assert max(s for s, _ in rows) > max(s for s, _ in first_rows), "the second session logged"
    assert not [r for r, n in Counter(rows).items() if n > 1], "a (step, metric) twice"

    tb = sorted(p.parent for p in (out / "tensorboard").rglob("events.out.tfevents.*"))
    assert len(set(tb)) == 1, f"TensorBoard events in several directories: {set(tb)}"
    assert tb and tb[0] == out / "tensorboard", "the resumed events go to the run's directory"

    runs = sorted((out / "wandb").glob("offline-run-*"))
    assert len(runs) == 2 and all(p.name.endswith(run_id) for p in runs), runs
    last = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert last["mfp"]["wandb_id"] == run_id
