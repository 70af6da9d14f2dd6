"""A checkpoint is used on other data as users do: a copy of the data set, a test-only folder, the
official layout with only `test_obs/`; what the network cannot read is refused naming the key."""

import json
import shutil

import numpy as np
import pytest
from sample_run import AV1_SAMPLE_IDS, mfp_run

from mfp.record import RunRecord


def _record(out) -> RunRecord:
    return RunRecord.read(out / "metrics.json")


def test_eval_on_a_copied_data_set_uses_the_checkpoint(av1_sample_run):
    run = av1_sample_run
    copy = run.tmp / "copied" / "elsewhere"
    shutil.copytree(run.root, copy)  # another folder, fresh mtimes
    out = run.tmp / "eval_copy"
    # chunking the agent encoders is memory, not model: a checkpoint evaluates either way
    mfp_run([*run.overrides(root=copy), "task=eval", f"ckpt_path={run.ckpt}",
             "model.net.chunk_rows=8", f"hydra.run.dir={out}"], cwd=run.tmp)
    rec = _record(out)
    assert rec.status == "ok" and "val/minFDE_6" in rec.val
    assert not list(out.glob("**/train*")), "eval built no training cache"


def test_predict_on_a_test_only_flat_folder(av1_sample_run):
    """A split file that lists only `test`: predict needs no train or val split."""
    run = av1_sample_run
    folder = run.tmp / "test_only"
    folder.mkdir()
    for i in AV1_SAMPLE_IDS[:2]:
        shutil.copy(run.root / f"{i}.csv", folder / f"{i}.csv")
    split = run.tmp / "test_only.json"
    split.write_text(json.dumps({"test": list(AV1_SAMPLE_IDS[:2])}))
    out = run.tmp / "predict_test_only"
    mfp_run([*run.overrides(root=folder, split_file=split), "task=predict",
             f"ckpt_path={run.ckpt}", f"hydra.run.dir={out}"], cwd=run.tmp)
    written = np.load(out / "predictions.npz")
    assert sorted(written["scene_id"].tolist()) == sorted(AV1_SAMPLE_IDS[:2])
    assert _record(out).num_predictions == 2


def test_predict_on_the_official_layout_with_only_test_obs(av1_sample_run):
    run = av1_sample_run
    root = run.tmp / "official"
    (root / "test_obs" / "data").mkdir(parents=True)
    for i in AV1_SAMPLE_IDS:
        # test_obs files carry the 20 observed steps only: the first 2 s of each sequence
        lines = (run.root / f"{i}.csv").read_text().splitlines()
        stamps = sorted({float(line.split(",")[0]) for line in lines[1:]})
        keep = {f"{t}" for t in stamps[:20]}
        body = [line for line in lines[1:] if f"{float(line.split(',')[0])}" in keep]
        (root / "test_obs" / "data" / f"{i}.csv").write_text("\n".join([lines[0], *body]) + "\n")
    overrides = [o for o in run.overrides(root=root) if not o.startswith("data.source.split_file")]
    out = run.tmp / "predict_official"
    mfp_run([*overrides, "task=predict", f"ckpt_path={run.ckpt}", f"hydra.run.dir={out}"],
            cwd=run.tmp)
    assert sorted(np.load(out / "predictions.npz")["scene_id"].tolist()) == sorted(AV1_SAMPLE_IDS)


@pytest.mark.parametrize("override, named", [
    ("data.source.radius=20.0", "radius: 50.0 in the checkpoint, 20.0 now (set data.source.radius)"),
    ("model.net.cv_anchor=false", "model.net.cv_anchor: True in the checkpoint, False now"),
])
def test_settings_that_change_the_inputs_or_the_model_are_refused(av1_sample_run, override,
                                                                  named):
    run = av1_sample_run
    out = run.tmp / f"refused_{override.split('=')[0]}"
    proc = mfp_run([*run.overrides(), "task=eval", f"ckpt_path={run.ckpt}", override,
                    f"hydra.run.dir={out}"], cwd=run.tmp, ok=False)
    assert proc.returncode != 0
    text = proc.stdout + proc.stderr
    assert "CheckpointMismatch" in text or "cannot be used on this run" in text
    assert named in text, text[-3000:]


def test_resuming_on_other_training_data_needs_ckpt_check_warn(av1_sample_run):
    run = av1_sample_run
    split = run.tmp / "other_train.json"
    ids = list(AV1_SAMPLE_IDS)
    split.write_text(json.dumps({"train": ids[1:4], "val": ids[3:], "test": ids}))
    base = [*run.overrides(split_file=split), f"ckpt_path={run.ckpt}", "trainer.max_epochs=2"]
    proc = mfp_run([*base, f"hydra.run.dir={run.tmp / 'resume_other'}"], cwd=run.tmp, ok=False)
    assert proc.returncode != 0 and "ckpt_check=warn" in proc.stdout + proc.stderr
    out = run.tmp / "resume_warn"
    proc = mfp_run([*base, "ckpt_check=warn", f"hydra.run.dir={out}"], cwd=run.tmp)
    assert "resuming anyway (ckpt_check=warn)" in proc.stdout + proc.stderr
    assert _record(out).status == "ok" and _record(out).epochs == 2


def test_a_submission_lists_what_it_lacks(av1_sample_run):
    """One malformed CSV among 21, skipped under on_error=skip: the submission holds the other 20
    and metrics.json names the skipped file with its reason."""
    from mfp.data.writers import read_argoverse_h5

    run = av1_sample_run
    folder = run.tmp / "with_broken"
    folder.mkdir()
    ids = [str(10001 + i) for i in range(20)]
    for n, i in enumerate(ids):
        shutil.copy(run.root / f"{AV1_SAMPLE_IDS[n % 5]}.csv", folder / f"{i}.csv")
    (folder / "10099.csv").write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,a,AGENT,x,2,PIT\n")
    split = run.tmp / "with_broken.json"
    split.write_text(json.dumps({"test": [*ids, "10099"]}))
    out = run.tmp / "predict_broken"
    mfp_run([*run.overrides(root=folder, split_file=split), "task=predict", "data.source.on_error=skip",
             f"ckpt_path={run.ckpt}", f"hydra.run.dir={out}"], cwd=run.tmp)
    rec = _record(out)
    assert rec.num_predictions == 20
    missing = rec.missing_predictions
    assert missing["count"] == 1 and missing["ids"] == []
    assert [r["file"].endswith("10099.csv") for r in missing["skipped_inputs"]] == [True]
    assert sorted(read_argoverse_h5(rec.submission)) == [int(i) for i in ids]


def test_resuming_on_a_copied_data_set_reuses_its_caches(av1_sample_run):
    """The same files elsewhere (another folder, fresh mtimes) are the same data: the run resumes
    and no cache is rebuilt."""
    run = av1_sample_run
    copy = run.tmp / "moved" / "csvs"
    shutil.copytree(run.root, copy)
    out = run.tmp / "resume_copy"
    proc = mfp_run([*run.overrides(root=copy), f"ckpt_path={run.ckpt}", "trainer.max_epochs=2",
                    f"hydra.run.dir={out}"], cwd=run.tmp)
    assert "built cache" not in proc.stdout + proc.stderr
    assert _record(out).status == "ok" and _record(out).epochs == 2


def test_eval_on_a_test_only_folder_scores_its_test_split(av1_sample_run):
    """A labelled folder whose split file lists only `test`: eval scores test, no val needed."""
    run = av1_sample_run
    split = run.tmp / "labelled_test_only.json"
    split.write_text(json.dumps({"test": list(AV1_SAMPLE_IDS)}))
    out = run.tmp / "eval_test_only"
    mfp_run([*run.overrides(split_file=split), "task=eval", "data.source.unlabeled_splits=[]",
             f"ckpt_path={run.ckpt}", f"hydra.run.dir={out}"], cwd=run.tmp)
    rec = _record(out)
    assert rec.status == "ok" and rec.val == {}
    assert rec.test["test/num_scenes"] == len(AV1_SAMPLE_IDS) and "test/minFDE_6" in rec.test
