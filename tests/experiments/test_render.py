"""experiments/results/render.py: well-formed Markdown and LaTeX tables."""

from __future__ import annotations

import re

import pytest

from experiments.results.collect import collect_runs
from experiments.results.paper_tables import build_tables
from experiments.results.render import Table, tex


def test_markdown_tables_are_well_formed(paper, logs):
    out = build_tables(collect_runs([logs]), paper, "val")
    for text in out.values():
        for block in text.split("\n\n"):
            rows = [line for line in block.splitlines() if line.startswith("|")]
            if rows:
                assert len({len(re.split(r"(?<!\\)\|", r)) for r in rows}) == 1, block
                assert set(rows[1]) <= set("|-"), block


def test_latex_output(paper, logs):
    out = build_tables(collect_runs([logs]), paper, "val", fmt="latex")
    t4 = out["table4"]
    assert t4.count("\\begin{tabular}") == 1 and "\\toprule" in t4 and "\\bottomrule" in t4
    assert "\\checkmark" in t4 and "$\\pm$" in t4 and "±" not in t4
    assert "\\texttt{ablation\\_tsam}" in t4 and "`" not in t4
    assert "\\label{tab:ours_ablation_components}" in t4
    for text in out.values():
        for table in text.split("\\begin{tabular}")[1:]:
            body = table.split("\\end{tabular}")[0]
            lines = [ln for ln in body.splitlines() if ln.endswith("\\\\")]
            ncols = len(re.split(r"(?<!\\)&", lines[0]))
            assert all(len(re.split(r"(?<!\\)&", ln)) == ncols for ln in lines), body
    assert "1.667 $\\pm$ 0.208" in t4
    assert "failed (see " in t4


def test_a_table_renders_both_ways():
    t = Table("Runs & 100% of `my_run`", ["Run", "minFDE_6"], label="tab:x")
    t.add(["`a_b`", "1.0 ± 0.1"])
    t.rule()
    t.add(["x|y", ""])
    t.notes.append("— means not run")
    assert t.markdown() == ("**Runs & 100% of `my_run`**\n\n| Run | minFDE_6 |\n|---|---|\n"
                            "| `a_b` | 1.0 ± 0.1 |\n| x\\|y |   |\n\n- — means not run")
    latex = t.latex()
    assert "\\caption{Runs \\& 100\\% of \\texttt{my\\_run}}" in latex
    assert "\\texttt{a\\_b} & 1.0 $\\pm$ 0.1 \\\\\n\\midrule\nx|y &  \\\\" in latex
    assert "--- means" not in latex and "-- means not run\\par" in latex


def test_tex_escapes_and_unpaired_backticks():
    assert tex("50% of $x_1$ ✓ ≥ 2") == "50\\% of \\$x\\_1\\$ \\checkmark $\\geq$ 2"
    assert tex("it`s") == "it's"


def test_a_row_must_fit_the_header():
    with pytest.raises(ValueError, match="2 cells under a header of 3"):
        Table("t", ["a", "b", "c"]).add(["1", "2"])
