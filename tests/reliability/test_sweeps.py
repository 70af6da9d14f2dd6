"""In a multirun where one job raises, the other jobs finish and keep their results;
the failed job's metrics.json says why; experiments/tables.py marks its row failed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .conftest import REPO, run_cli, tiny


def test_a_failing_job_does_not_end_the_sweep(tmp_path, cache_dir):
    sweep = tmp_path / "multi"
    # job 0 (seed 2) fails at run time: 2 modes cannot report K = 6; job 1 (seed 6) must still
    # run and finish. Two seeds of one row, so tables.py shows the row with one failed run.
    args = ["-m", "seed=2,6", "data.num_modes=${seed}",
            *tiny(tmp_path, cache_dir, ["callbacks=none"]), "callbacks=none",
            f"hydra.sweep.dir={sweep}"]
    run_cli(args, cwd=tmp_path)  # exits 0: a sweep's failures are recorded, not raised
    jobs = {int(p.name): json.loads((p / "metrics.json").read_text())
            for p in sweep.iterdir() if (p / "metrics.json").exists()}
    assert sorted(jobs) == [0, 1]
    assert jobs[0]["status"] == "failed" and "num_modes=2" in jobs[0]["error"]
    assert jobs[1]["status"] == "ok" and "val/minFDE_6" in jobs[1]["val"]
    assert "this job failed" in (sweep / "0" / "train.log").read_text()

    sys.path.insert(0, str(REPO / "experiments"))
    try:
        import tables
    finally:
        sys.path.remove(str(REPO / "experiments"))
    runs = tables.collect_runs(sweep)
    status = {Path(r["dir"]).name: r["status"] for r in runs}
    assert status == {"0": "failed", "1": "ok"}
    out = tmp_path / "tables.md"
    proc = subprocess.run(
        [sys.executable, str(REPO / "experiments" / "tables.py"), str(sweep), "--out", str(out)],
        capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    assert "1; 1 failed (see" in text and "0/train.log" in text
