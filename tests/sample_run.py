"""A tiny Argoverse 1 model trained on the real sample CSVs, for the tests that use a checkpoint
the way users do (on other data, from Python); `mfp_run` runs the CLI in a subprocess."""

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
AV1_SAMPLE = REPO.parent / "shared" / "data" / "argoverse1_forecasting_sample" / "forecasting_sample"
AV1_SAMPLE_IDS = ("2645", "3700", "3828", "3861", "4791")


def mfp_run(args: list[str], cwd: Path, ok: bool = True,
            timeout: int = 300) -> subprocess.CompletedProcess:
    """`python -m mfp.run ARGS` in a subprocess; with `ok`, a failure fails the test with its
    output."""
    env = dict(os.environ, WANDB_MODE="offline", PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "mfp.run", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)
    if ok and proc.returncode != 0:
        raise AssertionError(f"mfp.run {' '.join(args)} failed ({proc.returncode}):\n"
                             f"{proc.stdout[-2000:]}\n{proc.stderr[-5000:]}")
    return proc


@dataclass
class SampleRun:
    """A tiny Argoverse 1 model trained on the five real sample CSVs (a flat folder + split
    file), for the tests that use a checkpoint on other data."""

    tmp: Path
    root: Path              # the flat folder of <id>.csv the model was trained on
    split_file: Path        # {"train": 3 ids, "val": 2 ids, "test": all 5}
    ckpt: Path              # its last.ckpt

    def overrides(self, root: Path | None = None, split_file: Path | None = None) -> list[str]:
        """Tiny settings for `data=argoverse` on `root` (default: the training folder)."""
        return ["data=argoverse", f"data.root={root or self.root}",
                f"data.source.split_file={split_file or self.split_file}",
                "data.batch_size=2", "data.eval_batch_size=1", "data.preprocess_workers=0",
                "model.net.hidden=16", "model.net.heads=2", "model.net.temporal_layers=1",
                "model.net.social_layers=1", "model.net.mode_layers=1", "logger=csv",
                "callbacks.progress_bar=null", "trainer.enable_progress_bar=false",
                "trainer.enable_model_summary=false", "print_config=false",
                f"paths.cache_dir={self.tmp / 'cache'}", f"paths.log_dir={self.tmp / 'logs'}"]


