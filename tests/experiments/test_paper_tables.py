"""experiments/results/paper_tables.py: the layouts of Tables 1, 3, 4 and 5, failed and missing
rows, the data each table states; and experiments/paper_results.yaml against the lines of
paper.tex it cites."""

from __future__ import annotations

import json
import re

import pytest
import yaml
from fake_runs import NUSC, bench_job, cell, make_job, row_of

from experiments.results.collect import collect_runs
from experiments.results.paper_tables import PAPER_RESULTS, build_tables

ROOT = PAPER_RESULTS.parents[1]


def test_a_single_seed_shows_no_std(paper, logs):
    t5 = build_tables(collect_runs([logs]), paper, "val")["table5"]
    assert cell(t5, "`attention_dense`", "minADE_6 (ours)", "ID") == "1.700"
    assert cell(t5, "`attention_dense`", "Runs", "ID") == "1"


def test_a_row_whose_jobs_all_failed_says_so_with_the_log(paper, logs):
    t4 = build_tables(collect_runs([logs]), paper, "val")["table4"]
    row = row_of(t4, "`ablation_ssam`")
    runs = cell(t4, "`ablation_ssam`", "Runs", "ID")
    assert runs.startswith("failed (see ") and "train.log" in runs and "and 2 more" in runs
    assert "ablation_ssam,seed=1" in runs  # names the first failed job's directory
    assert cell(t4, "`ablation_ssam`", "minADE_6 (ours)", "ID") == "failed"
    assert "1.36" in row  # the paper's numbers are still there


def test_a_metric_some_runs_did_not_log_is_marked(paper, logs):
    out = build_tables(collect_runs([logs]), paper, "val")
    t4 = out["table4"]
    # ablation_trend: two seeds, only the first (base 1.1) logged brierFDE = 2.6 x 1.1
    assert cell(t4, "`ablation_trend`", "brierFDE_6 (ours)", "ID") == "2.860 (n=1)"
    # rows never run are dashes, the paper's numbers stay
    assert cell(t4, "`ablation_patch_loss`", "minADE_6 (ours)", "ID") == "—"
    assert cell(t4, "`ablation_patch_loss`", "Runs", "ID") == "—"
    assert cell(t4, "`ablation_patch_loss`", "minFDE_5 (paper)", "ID") == "2.96"
    assert cell(out["table5"], "`attention_weighted`", "minADE_6 (ours)", "ID") == "—"


def test_no_runs_gives_the_paper_tables(paper):
    out = build_tables([], paper, "val")
    assert set(out) == {"table1", "table4", "table5"}
    assert cell(out["table4"], "full model", "minADE_5 (paper)", "ID") == "1.34"
    assert cell(out["table4"], "full model", "minADE_5 (ours)", "ID") == "—"
    nusc, argo = out["table1"].split("**Table 1 (Argoverse 1 layout)")
    assert cell(nusc, "Ours (paper)", "minFDE_5", "Method") == "2.89"
    assert cell(argo, "Ours (paper)", "minADE_6", "Method") == "0.75"
    assert cell(argo, "mfp (ours)", "minADE_6", "Method") == "—"
    assert cell(argo, "mfp (ours)", "Data", "Method") == "not run"


def test_every_table_states_the_data_it_was_measured_on(paper, logs):
    out = build_tables(collect_runs([logs]), paper, "val")
    for name in ("table1", "table4", "table5"):
        assert "synthetic" in out[name] and "NOT comparable" in out[name], name
        assert "real" in out[name], name
    # the ablation tables compare with the paper's nuScenes numbers, and say that K differs
    assert "which are on real nuScenes" in out["table4"]
    assert "Our K = 6" in out["table4"] and "the paper's K = 5" in out["table4"]


def test_table1_puts_each_data_setting_in_its_convention_part(paper, logs):
    t1 = build_tables(collect_runs([logs]), paper, "val")["table1"]
    nusc, argo = t1.split("**Table 1 (Argoverse 1 layout)")
    # nuScenes part: the synthetic nuScenes-timing full model (base 0.8) at K = 5 and 10
    assert cell(nusc, "`synthetic_nuscenes`", "minADE_5", "Method") == "0.960"  # 0.8 * 6 / 5
    assert cell(nusc, "`synthetic_nuscenes`", "MR_10", "Method") == "0.080"
    assert cell(nusc, "MTR*", "minFDE_10", "Method") == "2.27"
    assert "`baseline_cv`" not in nusc  # the baseline ran at the Argoverse timing only
    # Argoverse part: the default full model and the baseline
    assert cell(argo, "mfp (ours, `mfp`)", "minADE_6", "Method") == "1.200 ± 0.200"
    assert cell(argo, "`baseline_cv`", "minADE_6", "Method") == "3.000"
    assert cell(argo, "HiVT64*", "minFDE_6", "Method") == "1.25"
    assert cell(argo, "EBMP*", "MR_6", "Method") == "—"


def test_nuscenes_timing_ablations_use_k5(paper, tmp_path):
    for i, name in enumerate(["synthetic_nuscenes", "ablation_tsam"]):
        make_job(tmp_path, f"{i}_job", name, 1, 1.0 + i, data=NUSC)
    t4 = build_tables(collect_runs([tmp_path]), paper, "val")["table4"]
    assert cell(t4, "`ablation_tsam`", "minADE_5 (ours)", "ID") == "2.400"  # 2.0 * 6 / 5
    assert cell(t4, "`synthetic_nuscenes`", "brierFDE_5 (ours)", "ID") == "3.120"  # 2.6 * 6 / 5
    assert "Our K =" not in t4


def test_runs_without_a_table_row_are_listed_apart(paper, tmp_path):
    make_job(tmp_path, "0_job", "my_sweep", 1, 1.0)
    out = build_tables(collect_runs([tmp_path]), paper, "val")
    assert cell(out["other"], "`my_sweep`", "minFDE_6", "Run") == "2.100"


def test_table3_reads_bench_json_and_the_timed_checkpoint(paper, tmp_path):
    train = make_job(tmp_path, "train", "mfp", 1, 1.0)
    bench_job(tmp_path, "bench", train / "checkpoints" / "epoch_003.ckpt", {"1": 4.25, "32": 40.0})
    t3 = build_tables(collect_runs(tmp_path), paper)["table3"]
    assert "| CRAT-Pred | map-free | 178 | 1.44 |" in t3
    ours = row_of(t3, "mfp (ours")
    assert ours[2] == "4.25 (batch 32: 1.25 per scene)"
    assert ours[3] == "2.100 (val, `mfp`, synthetic, Argoverse 1 convention, K = 6)"
    assert ours[4] == "Test CPU, 2 threads, torch 2.13.0"
    assert "ours are medians of 100 timed forwards after 10 warm-up ones" in t3


def test_table3_states_each_timing_protocol(paper, tmp_path):
    bench_job(tmp_path, "a", None, {"1": 1.0}, iters=100, warmup=10)
    bench_job(tmp_path, "b", None, {"1": 1.0}, iters=20, warmup=2, rounds=5)
    t3 = build_tables(collect_runs(tmp_path), paper)["table3"]
    assert ("medians of 100 timed forwards after 10 warm-up ones / 20 timed forwards in 5 "
            "alternating rounds after 2 warm-up ones (mfp/bench)") in t3


def test_table3_states_operators_and_fraction_of_peak(paper, tmp_path):
    d = bench_job(tmp_path, "bench", None, {"1": 2.5, "64": 60.0}, backend="aoti")
    report = d / "bench.json"
    b = json.loads(report.read_text())
    b["batches"]["1"]["operator_calls"] = {"model[eager]": {"top_level": 397, "nested": 1600}}
    b["batches"]["1"]["timings"]["model[aoti]"]["fraction_of_fp32_peak"] = 0.01
    b["batches"]["64"]["timings"]["model[aoti]"]["fraction_of_fp32_peak"] = 0.25
    b["batches"]["64"]["timings"]["model[eager]"] = {"median_ms": 70.0, "fraction_of_fp32_peak": 0.2}
    report.write_text(json.dumps(b))
    ours = row_of(build_tables(collect_runs(tmp_path), paper)["table3"], "mfp (ours")
    assert ours[6:] == ["397", "25.0 % at batch 64; eager 20.0 %"]
    paper_row = row_of(build_tables(collect_runs(tmp_path), paper)["table3"], "CRAT-Pred")
    assert paper_row[6:] == ["—", "—"]


def test_table3_shows_a_peer_timed_beside_the_model_and_the_ratios(paper, tmp_path):
    d = bench_job(tmp_path, "bench", None, {"1": 1.0, "32": 16.0}, backend="aoti")
    report = d / "bench.json"
    b = json.loads(report.read_text())
    for bs, (eager, peer) in {"1": (2.0, 1.6), "32": (20.0, 20.0)}.items():
        b["batches"][bs]["timings"]["model[eager]"] = {"median_ms": eager}
        b["batches"][bs]["timings"]["peer_crat_pred[eager]"] = {
            "median_ms": peer, "fraction_of_fp32_peak": 0.1 if bs == "1" else 0.3}
    b["batches"]["1"]["operator_calls"] = {"model[eager]": {"top_level": 219},
                                           "peer_crat_pred[eager]": {"top_level": 158}}
    report.write_text(json.dumps(b))
    t3 = build_tables(collect_runs(tmp_path), paper)["table3"]
    peer = row_of(t3, "CRAT-Pred (rebuilt")
    assert peer[2] == "1.60 (batch 32: 0.62 per scene)"
    assert peer[6:] == ["158", "30.0 % at batch 32"]
    assert ("mfp (aoti) / CRAT-Pred: 0.62x at batch 1, 0.80x at batch 32; "
            "mfp (eager) / CRAT-Pred: 1.25x at batch 1, 1.00x at batch 32.") in t3


def test_table3_beside_a_compiled_backend_shows_eager_too(paper, tmp_path):
    d = bench_job(tmp_path, "bench", None, {"1": 2.5}, backend="compile")
    report = d / "bench.json"
    b = json.loads(report.read_text())
    b["batches"]["1"]["timings"]["model[eager]"] = {"median_ms": 4.0}
    report.write_text(json.dumps(b))
    ours = row_of(build_tables(collect_runs(tmp_path), paper)["table3"], "mfp (ours")
    assert ours[0] == "mfp (ours, `mfp`, compile)" and ours[2] == "2.50; eager 4.00"
    assert ours[3] == "—"  # no training run holds the timed weights


def test_bad_stage_or_format_is_refused(paper):
    with pytest.raises(ValueError, match="stage"):
        build_tables([], paper, "train")
    with pytest.raises(ValueError, match="fmt"):
        build_tables([], paper, "val", fmt="html")


# ----------------------------------------------------------------------------- paper numbers
def _paper_tex():
    for base in (ROOT, ROOT.parent):
        p = base / "shared" / "paper" / "paper.tex"
        if p.is_file():
            return p
    return None


def _numbers(tex_line: str) -> list[float]:
    line = re.sub(r"\\cite\{[^}]*\}", "", tex_line.split("%")[0])
    line = line.replace("\\multicolumn{2}{c}", "")
    return [float(x) for x in re.findall(r"(?<![\w.+])\d+(?:\.\d+)?(?![\w'.])", line)]


def test_paper_results_match_the_lines_of_paper_tex_they_cite(paper):
    tex = _paper_tex()
    if tex is None:
        pytest.skip("shared/paper/paper.tex is not in this checkout")
    tex_lines = tex.read_text().splitlines()
    checked = 0
    for line in PAPER_RESULTS.read_text().splitlines():
        m = re.search(r"^\s*- (\{.*\})\s*# paper\.tex:(\d+)$", line)
        if not m:
            continue
        row = yaml.safe_load(m.group(1))
        source = tex_lines[int(m.group(2)) - 1]
        metrics = [k for k in row if re.match(r"(minADE|minFDE|MR|brierFDE)_\d+$", k)
                   or k == "inference_ms"]
        values = ([float(row["id"])] if "id" in row else []) + \
            [float(row[k]) for k in metrics if row[k] is not None]
        assert _numbers(source) == values, (line, source)
        cells = [c.strip().replace("\\multicolumn{2}{c}", "").strip("{} \\")
                 for c in source.split("%")[0].split("&")]
        slashes = sum(c == "/" for c in cells) - (row.get("pub") == "/")
        assert slashes == sum(row[k] is None for k in metrics), (line, source)
        checked += 1
    n_rows = sum(len(paper[t][d]["rows"]) for t in ("table1", "table2")
                 for d in ("nuscenes", "argoverse"))
    n_rows += sum(len(paper[t]["rows"]) for t in ("table3", "table4", "table5"))
    assert checked == n_rows == 8 + 8 + 9 + 6 + 6 + 6 + 4


def test_paper_rows_match_the_experiment_configs(paper):
    for number in (4, 5):
        for row in paper[f"table{number}"]["rows"]:
            name = row["run_name"]
            if name == "mfp":
                continue
            cfg = yaml.safe_load((ROOT / "conf" / "experiment" / f"{name}.yaml").read_text())
            assert cfg["run_name"] == name
            assert f"table{number}" in cfg["tags"]


def test_ablation_tables_compare_the_k_nearest_the_papers():
    from experiments.results.paper_tables import _block_k
    assert _block_k(("av1_real", "argoverse", (1, 6)), 5) == 6  # not the most probable mode alone
    assert _block_k(("nuscenes", "nuscenes", (5, 10)), 5) == 5
    assert _block_k(("synthetic", "argoverse", (6,)), 5) == 6
    assert _block_k(("x", "nuscenes", (4, 6)), 5) == 6  # a tie takes the larger K
