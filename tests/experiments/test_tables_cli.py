"""experiments/tables.py, the command line: both formats, the RESULTS.md and README sections,
figures, errors; run as the README runs it."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
from fake_runs import cell, corruption_logs, edit_job

ROOT = Path(__file__).resolve().parents[2]
TABLES_PY = ROOT / "experiments" / "tables.py"


@pytest.fixture(scope="module")
def tables():
    spec = importlib.util.spec_from_file_location("mfp_experiments_tables", TABLES_PY)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cli_writes_both_formats_and_a_results_section(tables, logs, tmp_path, capsys):
    out = tmp_path / "tables.txt"
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\nHand-written notes.\n")
    argv = [str(logs / "train"), "--format", "both", "--out", str(out),
            "--results-md", str(results)]
    assert tables.main(argv) == 0
    text = out.read_text()
    assert "| ID | Row |" in text and "\\begin{tabular}" in text
    err = capsys.readouterr().err
    assert "17 job directories, 4 failed" in err and "ablation_ssam" in err
    section = results.read_text()
    assert section.startswith("# Results\n\nHand-written notes.\n")
    assert "Generated on " in section and "17 job directories, 4 failed" in section
    budget = section.split("**Runs and budget**")[1]
    assert cell(budget, "`ablation_ssam`", "Status", "Run").startswith("failed (see ")
    # a second run replaces the section, keeps the rest
    assert tables.main([str(logs / "train/runs"), "--results-md", str(results)]) == 0
    again = results.read_text()
    assert again.count("<!-- experiments/tables.py: begin -->") == 1
    assert "Hand-written notes." in again and "2 job directories, 0 failed" in again


def test_cli_prints_markdown_to_stdout(tables, logs, capsys):
    assert tables.main([str(logs), "--stage", "test"]) == 0
    out = capsys.readouterr().out
    assert "Table 1 (nuScenes layout)" in out and "Table 5" in out and "\\begin" not in out
    assert "test split" in out


def test_a_missing_directory_exits_2_with_the_path(tables, tmp_path, capsys):
    assert tables.main([str(tmp_path / "logs/typo")]) == 2
    assert "logs/typo does not exist" in capsys.readouterr().err


def test_readme_section_and_figures(tables, tmp_path):
    logs = corruption_logs(tmp_path / "logs")
    lc = logs / "train_mfp_1" / "plots" / "learning_curves.png"
    lc.parent.mkdir()
    lc.write_bytes(b"\x89PNG fake")
    edit_job(logs / "train_mfp_1", metrics_update={"learning_curves": str(lc)})
    readme = tmp_path / "README.md"
    readme.write_text("# title\n\n## What you get\n\nintro\n")
    assert tables.main([str(logs), "--readme", str(readme), "--figures", str(tmp_path / "docs"),
                        "--results-md", str(tmp_path / "RESULTS.md")]) == 0
    text = readme.read_text()
    begin = "<!-- experiments/tables.py --readme: begin -->"
    assert text.startswith("# title") and text.count(begin) == 1
    assert "![Learning curves" in text and "(docs/learning_curves.png)" in text
    assert "| synthetic, Argoverse 1 convention, K = 6 | `mfp` |" in text
    assert (tmp_path / "docs" / "corruption.png").is_file()
    assert "![robustness to outliers](docs/corruption.png)" in (tmp_path / "RESULTS.md").read_text()
    tables.main([str(logs), "--readme", str(readme)])  # rerun replaces, never appends
    assert readme.read_text().count(begin) == 1


def test_the_script_runs_from_anywhere_without_torch(logs, tmp_path):
    """`python experiments/tables.py DIR` as experiments/README.md runs it, from another working
    directory; the whole command imports no torch."""
    probe = ("import runpy, sys; sys.argv = sys.argv[1:]\n"
             "try:\n    runpy.run_path(sys.argv[0], run_name='__main__')\n"
             "except SystemExit as e:\n    code = e.code\n"
             "assert 'torch' not in sys.modules, 'tables.py imported torch'\n"
             "sys.exit(code)\n")
    proc = subprocess.run([sys.executable, "-c", probe, str(TABLES_PY), str(logs), "--out",
                           str(tmp_path / "t.md")], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Table 4" in (tmp_path / "t.md").read_text()
