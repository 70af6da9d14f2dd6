"""mfp.record.RunRecord, the schema of metrics.json: what the writer puts in, the reader gets
back, whatever the version; unknown keys survive; writes are atomic."""

from __future__ import annotations

import json

import pytest

from mfp.record import VERSION, DataInfo, RunRecord


def test_a_record_round_trips_through_metrics_json(tmp_path):
    record = RunRecord(task="train", run_name="ablation_tsam", seed=3, tags=["ablation"],
                       status="ok", val={"val/minFDE_6": 1.25}, test={"test/minFDE_6": 1.5},
                       data=DataInfo(source="synthetic", convention="argoverse", ks=[6],
                                     timing={"dt": 0.1, "t_hist": 20, "t_fut": 30}),
                       epochs=2, best_checkpoint="/x/epoch_001.ckpt")
    back = RunRecord.read(record.write(tmp_path / "metrics.json"))
    assert back == record
    assert back.metric("val/minFDE_6") == 1.25 and back.metric("test/minFDE_6") == 1.5
    assert back.metric("val/MR_6") is None


def test_unset_fields_are_left_out_of_the_file(tmp_path):
    payload = json.loads(RunRecord(task="bench", report="bench.json").write(
        tmp_path / "m.json").read_text())
    assert payload["version"] == VERSION and payload["report"] == "bench.json"
    assert "best_checkpoint" not in payload and "test" not in payload and "plots" not in payload


def test_a_file_without_version_reads_as_version_0_keeping_unknown_keys(tmp_path):
    old = {"task": "Task.eval", "run_name": "mfp", "seed": 1, "status": "ok",
           "val": {"val/minFDE_6": 2.0}, "gpu_hours": 0.5}
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(old))
    record = RunRecord.read(path)
    assert record.version == 0 and record.task == "eval" and record.extra == {"gpu_hours": 0.5}
    again = json.loads(record.write(tmp_path / "again.json").read_text())
    assert again["gpu_hours"] == 0.5 and again["val"] == old["val"]


@pytest.mark.parametrize("text, says", [("{\"task\": ", "is not valid JSON"),
                                        ("[1, 2]", "a run record is a JSON object")])
def test_a_damaged_file_is_refused_naming_it(tmp_path, text, says):
    path = tmp_path / "metrics.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=says) as err:
        RunRecord.read(path)
    assert str(path) in str(err.value)


def test_a_write_leaves_no_temporary_file(tmp_path):
    RunRecord(task="train").write(tmp_path / "metrics.json")
    RunRecord(task="train", status="failed", error="ValueError: x").write(
        tmp_path / "metrics.json")
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    assert RunRecord.read(tmp_path / "metrics.json").status == "failed"
