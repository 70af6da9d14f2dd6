"""experiments/results/readme.py: the RESULTS.md section (budget, revisions, tables) and the
README headline, each patched in between its markers."""

from __future__ import annotations

import datetime as dt

from fake_runs import ARGO, cell, edit_job, eth_logs, make_job, row_of

from experiments.results.collect import collect_runs
from experiments.results.readme import (
    BEGIN,
    END,
    README_BEGIN,
    readme_markdown,
    results_markdown,
    write_section,
)
from experiments.results.studies import load_reference


def test_results_section_states_budget_revisions_and_failures(paper, logs):
    section = results_markdown(collect_runs([logs]), paper, "val", [logs],
                               today=dt.date(2026, 1, 5))
    assert section.startswith(BEGIN + "\n## Results (val split)\n\nGenerated on 2026-01-05 by ")
    assert section.rstrip().endswith(END)
    assert "17 job directories, 4 failed." in section
    assert "Git revision(s): `abc123` (15 runs)." in section  # the 2 killed jobs wrote none
    assert "not comparable with the paper's real-data numbers" in section
    budget = section.split("**Runs and budget**")[1].split("\n\n**")[0]
    assert cell(budget, "`mfp`", "Epochs", "Run") == "8"
    assert cell(budget, "`mfp`", "Train scenes", "Run") == "6000"
    assert cell(budget, "`mfp`", "Parameters", "Run") == "473,827"
    assert cell(budget, "`mfp`", "Wall time / run", "Run") == "122 s"  # 121, 122, 123 s
    assert cell(budget, "`synthetic_nuscenes`", "Train scenes", "Run") == "2000"
    assert cell(budget, "`baseline_cv`", "Epochs", "Run") == "not trained (no parameters)"
    assert cell(budget, "`ablation_ssam`", "Epochs", "Run") == "max 8"
    assert cell(budget, "`ablation_ssam`", "Status", "Run").startswith("failed (see ")
    for table in ("Table 1 (nuScenes layout)", "Table 4", "Table 5"):
        assert table in section


def test_a_superseded_failure_is_counted_as_such(paper, logs):
    rerun = logs / "train/multiruns/2026-01-02_09-00-00_mfp"
    rerun.mkdir(parents=True)
    make_job(rerun, "0_+experiment=ablation_filter,seed=3", "ablation_filter", 3, 2.4)
    section = results_markdown(collect_runs([logs]), paper)
    assert ("18 job directories, 4 failed (1 superseded by a finished run of the same row and "
            "seed).") in section


def test_readme_headline_sets_the_full_model_against_the_baseline(tmp_path):
    make_job(tmp_path, "mfp", "mfp", 1, 1.0)
    make_job(tmp_path, "cv", "baseline_cv", 1, 3.0, parameters=0)
    eth_logs(tmp_path / "eth")
    av1 = {**ARGO, "source": "argoverse"}
    make_job(tmp_path, "av1", "mfp", 1, 0.9, data=av1)
    edit_job(tmp_path / "av1", cfg_update={"data": {"source": {"split_file": "av1_real"}}})
    text = readme_markdown(collect_runs(tmp_path), "val", load_reference(), {}, tmp_path)
    assert text.startswith(README_BEGIN)
    assert row_of(text, "| synthetic, Argoverse 1 convention, K = 6 | `mfp` |")[2:] == \
        ["1.00", "2.10", "0.10", "1"]
    assert row_of(text, "`baseline_cv`")[2:5] == ["3.00", "6.30", "0.30"]
    assert row_of(text, "`mfp`")[0] == "synthetic, Argoverse 1 convention, K = 6"
    assert row_of(text, "av1_real (Argoverse 1 subset")[1:3] == ["`mfp`", "0.90"]
    peer = row_of(text, "(reported, ")
    assert peer[0].startswith("av1_real") and peer[-1] == "—"
    # ETH/UCY: the mean over the five folds of test minADE_20 = 1.05 * 0.3 * (0.1 ... 0.5)
    assert row_of(text, "ETH/UCY (real), mean of 5 folds, K = 20 | `ethucy`")[2] == "0.09"


def test_write_section_replaces_its_own_part_and_keeps_the_rest(tmp_path):
    path = tmp_path / "RESULTS.md"
    write_section(path, f"{BEGIN}\nfirst\n{END}\n")
    assert path.read_text() == f"{BEGIN}\nfirst\n{END}\n"  # a new file is the section
    path.write_text(f"# Results\n\nnotes\n\n{BEGIN}\nfirst\n{END}\n\ntail\n")
    write_section(path, f"{BEGIN}\nsecond\n{END}\n")
    assert path.read_text() == f"# Results\n\nnotes\n\n{BEGIN}\nsecond\n{END}\n\ntail\n"
    other = tmp_path / "README.md"
    other.write_text("# title\n\nintro\n")
    write_section(other, f"{README_BEGIN}\nbody\nend\n", README_BEGIN, "end")
    assert other.read_text() == f"# title\n\nintro\n\n{README_BEGIN}\nbody\nend\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md", "RESULTS.md"]  # no temp
