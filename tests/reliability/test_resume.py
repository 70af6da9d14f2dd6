"""A training run killed with SIGKILL resumes with
`ckpt_path=last` and ends bit-identical (CPU) to a run that was never interrupted; damaged or
foreign checkpoints are refused saying what does not match."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mfp.checkpoints import CheckpointMismatchError
from mfp.run import run

from .conftest import kill_when, spawn, tiny

# 320 training scenes / batch 16 = 20 steps per epoch: long enough to be killed inside
LONGER = ["data.source.num_scenes.train=320", "trainer.max_epochs=3"]
STEPS = ["callbacks.step_checkpoint.every_n_train_steps=3"]


def metrics(d: Path) -> dict:
    return json.loads((d / "metrics.json").read_text())


def weights(d: Path) -> dict:
    return torch.load(d / "checkpoints" / "last.ckpt", map_location="cpu",
                      weights_only=True)["state_dict"]


def comparable(d: Path) -> dict:
    """metrics.json without what legitimately differs between two runs: times and the run's own
    directory inside paths."""
    m = json.loads((d / "metrics.json").read_text().replace(str(d), "<run dir>"))
    return {k: v for k, v in m.items() if not k.endswith("_time_s")}


def killed_run(tmp_path, cache_dir, name, extra, ready, max_delay, rng) -> Path:
    """A run SIGKILLed a random 0..max_delay s after `ready(out)` holds; up to 4 attempts with
    shorter delays, since a fast machine can finish a run before the kill lands."""
    for attempt in range(4):
        out = tmp_path / f"{name}{attempt}"
        argv = ["-m", "mfp.run", *tiny(tmp_path, cache_dir, extra), *extra, f"hydra.run.dir={out}"]
        delay = rng.uniform(0.0, max_delay) / (attempt + 1)
        if kill_when(spawn(argv, tmp_path), lambda o=out: ready(o), delay):
            return out
    raise AssertionError("every run finished before it could be killed")


def assert_same_run(resumed: Path, reference: Path) -> None:
    a, b = comparable(resumed), comparable(reference)
    assert a["status"] == "ok" and a == b, (a, b)
    wa, wb = weights(resumed), weights(reference)
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa), "the weights differ bit-wise"


@pytest.mark.slow  # intermittent under CPU load: some kill points resume to other val metrics
def test_killed_mid_epoch_resumes_bit_identically(compose_cfg, tmp_path, cache_dir, fault_rng):
    """One random SIGKILL after a step checkpoint (the test below does more). Failures seen only
    while the machine was loaded (MFP_FAULT_SEED=1454829878, 107816561, 599910371); replays on
    an idle machine pass, so the kill point that breaks bit-identity is still to be found."""
    extra = ["data.source.num_scenes.train=192", "trainer.max_epochs=2", *STEPS]
    reference = tmp_path / "reference"
    run(compose_cfg(extra, output=reference))
    out = killed_run(tmp_path, cache_dir, "mid", extra,
                     lambda o: (o / "checkpoints" / "last.ckpt").exists(), 0.6, fault_rng)
    run(compose_cfg(extra + ["ckpt_path=last"], output=out))
    assert_same_run(out, reference)
    # the learning curves survive the kill: every row the uninterrupted run logged, each once.
    # Lightning's epoch means of training losses restart at a mid-epoch resume (they average the
    # steps after it), so those are compared for presence only.
    resumed, uninterrupted = csv_rows(out), csv_rows(reference)
    assert [r for r in resumed if "_epoch" not in r[1]] == \
        [r for r in uninterrupted if "_epoch" not in r[1]]
    assert [r[:2] for r in resumed if "_epoch" in r[1]] == \
        [r[:2] for r in uninterrupted if "_epoch" in r[1]]


def csv_rows(d: Path) -> list[tuple]:
    """csv/metrics.csv as sorted (step, metric, value) rows, values to 6 significant digits."""
    import csv

    with open(d / "csv" / "metrics.csv", newline="") as f:
        rows = [(int(float(r["step"])), k, f"{float(v):.6g}") for r in csv.DictReader(f)
                for k, v in r.items() if v not in ("", None) and k not in ("step", "epoch")
                and not k.endswith("_time_s")]  # every row repeats its epoch
    assert len(rows) == len(set(rows)), "a (step, metric) appears twice"
    return sorted(rows)


def test_same_seed_same_metrics(compose_cfg, tmp_path):
    """Two runs with one seed and config give the same metrics.json (trainer.deterministic
    is on in the tests' tiny settings)."""
    run(compose_cfg(["callbacks=none"], output=tmp_path / "a"))
    run(compose_cfg(["callbacks=none"], output=tmp_path / "b"))
    a, b = comparable(tmp_path / "a"), comparable(tmp_path / "b")
    assert a == b and a["val"]


def test_mismatched_or_damaged_checkpoints_are_refused_saying_why(compose_cfg, tmp_path):
    out = tmp_path / "run"
    run(compose_cfg([], output=out))
    # another model: the weights that do not fit and the settings that differ are named
    with pytest.raises(CheckpointMismatchError) as err:
        run(compose_cfg([f"ckpt_path={out / 'checkpoints' / 'last.ckpt'}", "trainer.max_epochs=2",
                         "model.net.hidden=32"], output=tmp_path / "other"))
    msg = str(err.value)
    assert "does not fit this model" in msg and "differ in shape" in msg
    assert "model.net.hidden: 16 in the checkpoint, 32 now" in msg
    # a checkpoint cut short (a full disk, a copy that died): refused, the file named
    last = out / "checkpoints" / "last.ckpt"
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    with pytest.raises(CheckpointMismatchError, match="cannot read checkpoint .*last.ckpt"):
        run(compose_cfg(["ckpt_path=last", "trainer.max_epochs=2"], output=out))


@pytest.mark.slow
def test_killed_runs_resume_bit_identically(compose_cfg, tmp_path, cache_dir, fault_rng):
    reference = tmp_path / "reference"
    run(compose_cfg(LONGER + STEPS, output=reference))
    ckpts = reference / "checkpoints"
    assert (ckpts / "last.ckpt").exists()

    # 1. killed at a random point after the first epoch boundary (the epoch-0 checkpoint)
    out = killed_run(tmp_path, cache_dir, "epoch", LONGER + STEPS,
                     lambda o: (o / "checkpoints" / "epoch_000.ckpt").exists(), 1.5, fault_rng)
    assert not (out / "metrics.json").exists()
    run(compose_cfg(LONGER + STEPS + ["ckpt_path=last"], output=out))
    assert_same_run(out, reference)

    # 2. killed mid-epoch, after a step checkpoint of the first epoch: the sampler skips the
    #    batches the killed run trained on, every RNG stream continues where it stood
    out = killed_run(tmp_path, cache_dir, "mid", LONGER + STEPS,
                     lambda o: (o / "checkpoints" / "last.ckpt").exists(), 0.4, fault_rng)
    saved = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert "rng_states" in saved and "TrajectoryDataModule" in saved
    run(compose_cfg(LONGER + STEPS + ["ckpt_path=last"], output=out))
    assert_same_run(out, reference)
