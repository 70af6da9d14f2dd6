"""The generated sections of experiments/RESULTS.md and README.md, and patching them in.

Each section sits between its two HTML-comment markers; writing it again replaces what is
between them and keeps the hand-written rest of the file (a file without the markers gets the
section appended).
"""

from __future__ import annotations

import datetime as _dt
import os
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from .aggregate import (
    DASH,
    Blocks,
    aggregate,
    block_timing,
    fmt_paper,
    group_runs,
    kept_dirs,
    main_k,
    metric_cells,
    runs_cell,
    seeds_of,
)
from .collect import EVALUATED_TASKS, Job, display_path
from .names import data_label, full_and_baselines, is_ethucy, short_label
from .paper_tables import build_tables
from .render import Table

BEGIN, END = "<!-- experiments/tables.py: begin -->", "<!-- experiments/tables.py: end -->"
README_BEGIN = "<!-- experiments/tables.py --readme: begin -->"
README_END = "<!-- experiments/tables.py --readme: end -->"


def budget_table(runs: list[Job]) -> Table:
    """Per row and data setting: seeds, epochs, train scenes, parameters, wall time, status."""
    t = Table("Runs and budget", ["Run", "Data", "Seeds", "Epochs", "Train scenes", "Parameters",
                                  "Wall time / run", "Status"])
    for key, rows in group_runs(runs).items():
        label = data_label(key, block_timing(rows))
        for name in sorted(rows):
            rs = rows[name]
            ok = [r for r in rs if r["status"] == "ok"]
            epochs = sorted({r["epochs"] for r in ok if r["epochs"] is not None})
            max_epochs = sorted({r["max_epochs"] for r in rs if r["max_epochs"] is not None})
            if epochs:
                ep = "/".join(map(str, epochs))
            elif ok and all(r["parameters"] == 0 for r in ok):
                ep = "not trained (no parameters)"
            elif max_epochs:
                ep = "max " + "/".join(map(str, max_epochs))
            else:
                ep = DASH
            scenes = sorted({str(r["train_scenes"]) for r in rs if r["train_scenes"] is not None})
            limits = sorted({str(r["limit_train_batches"]) for r in rs
                             if r["limit_train_batches"] not in (None, 1.0)})
            sc = "/".join(scenes) if scenes else "full split"
            if limits:
                sc += f" (limit_train_batches={'/'.join(limits)})"
            params = sorted({r["parameters"] for r in ok if r["parameters"] is not None})
            walls = [float(r["wall_time_s"]) for r in ok if r["wall_time_s"] is not None]
            wall = f"{np.mean(walls):.0f} s" if walls else DASH
            t.add([f"`{name}`", label, seeds_of(rs) or DASH, ep, sc,
                   "/".join(f"{p:,}" for p in params) or DASH, wall, runs_cell(rs)])
    return t


def headline_table(blocks: Blocks, stage: str, reference: dict, digits: int) -> Table:
    """README's table: per data setting, the full model against the constant-velocity baseline
    (and the av1_real peer) at the setting's largest K; ETH/UCY as the mean over its folds."""
    t = Table(f"Headline results ({stage} split; ETH/UCY: test split, averaged over the folds)",
              ["Data", "Model", "minADE", "minFDE", "MR", "Runs"])
    eth: dict[str, list[Job]] = defaultdict(list)
    for key, rows in blocks.items():
        k = main_k(key)
        if k is None:
            continue
        if is_ethucy(key):
            for n in ("ethucy", "baseline_cv"):
                eth[n] += rows.get(n, [])
            continue
        for n in full_and_baselines(rows):
            rs = rows[n]
            t.add([short_label(key), f"`{n}`",
                   *metric_cells(rs, stage, [f"minADE_{k}", f"minFDE_{k}", f"MR_{k}"], digits),
                   runs_cell(rs)])
        if key[0] == "av1_real":
            for row in (reference.get("av1_real") or {}).get("rows") or []:
                v = row.get("val") or {}
                if f"minFDE_{k}" in v:
                    t.add([short_label(key), f"{row['method']} (reported, {row['budget']})",
                           *(fmt_paper(v.get(m)) for m in (f"minADE_{k}", f"minFDE_{k}", f"MR_{k}")),
                           DASH])
    for n, rs in eth.items():
        folds = defaultdict(list)
        for r in rs:
            folds[r["data"]["source"]].append(r)
        cells = []
        for m in ("minADE_20", "minFDE_20", "MR_20"):
            means = [aggregate(f, "test", m)["mean"] for f in folds.values()]
            ok = [v for v in means if v is not None]
            # the mean over folds of each fold's mean (the literature's AVG column)
            cells.append(f"{np.mean(ok):.{digits}f}" if ok and len(ok) == len(means) else DASH)
        if rs:
            t.add([f"ETH/UCY (real), mean of {len(folds)} folds, K = 20", f"`{n}`", *cells,
                   runs_cell(rs)])
    return t


def results_markdown(runs: list[Job], paper: dict | None = None, stage: str = "val",
                     sources=(), digits: int = 3, today: _dt.date | None = None,
                     reference: dict | None = None, figures: dict[str, Path] | None = None,
                     relative_to: Path | None = None) -> str:
    """A self-contained RESULTS.md section: date, git revisions, budget, then the tables (and
    the figures of `write_figures`, linked relative to `relative_to`)."""
    today = today or _dt.date.today()
    evaluated = [r for r in runs if r["task"] is None or r["task"] in EVALUATED_TASKS]
    revs = Counter(r["git_revision"] for r in evaluated if r["git_revision"])
    finished = [r["finished"] for r in evaluated if r["finished"]]
    lines = [BEGIN, f"## Results ({stage} split)", "",
             f"Generated on {today.isoformat()} by `python experiments/tables.py"
             + "".join(f" {display_path(Path(s))}" for s in sources)
             + f" --stage {stage} --results-md ...`."]
    if finished:
        first = _dt.datetime.fromtimestamp(min(finished)).strftime("%Y-%m-%d %H:%M")
        last = _dt.datetime.fromtimestamp(max(finished)).strftime("%Y-%m-%d %H:%M")
        lines.append(f"Runs finished between {first} and {last}.")
    failed = [r for r in evaluated if r["status"] != "ok"]
    kept = kept_dirs(runs)
    superseded = sum(r["dir"] not in kept for r in failed)
    lines.append(f"{len(evaluated)} job directories, {len(failed)} failed"
                 + (f" ({superseded} superseded by a finished run of the same row and seed)"
                    if superseded else "") + ".")
    if revs:
        lines.append("Git revision(s): " + ", ".join(f"`{rev}` ({n} runs)" for rev, n in
                                                    revs.most_common()) + ".")
    else:
        lines.append("Git revision: unknown (no metrics.json recorded one).")
    if any(r["data"].get("source") == "synthetic" for r in evaluated):
        lines.append("")
        lines.append("Numbers on synthetic scenes measure mfp against itself (rows of one table, "
                     "the constant-velocity baseline); they are not comparable with the paper's "
                     "real-data numbers printed beside them.")
    lines += ["", budget_table(runs).markdown(), ""]
    tables = build_tables(runs, paper, stage, "markdown", digits, reference)
    for name in tables:
        lines.append(tables[name] + "\n")
        if name == "corruption" and figures and figures.get("corruption"):
            lines.append(f"![robustness to outliers]({_rel(figures['corruption'], relative_to)})\n")
    lines.append(END)
    return "\n".join(lines) + "\n"


def _rel(path: Path, base: Path | None) -> str:
    return os.path.relpath(path, base) if base is not None else str(path)


_CAPTIONS = {"scenes": "Predicted modes on real Argoverse 1 validation scenes (`task=plot`)",
             "learning_curves": "Learning curves written at the end of a training run",
             "corruption": "Full model vs `ablation_filter` as outliers are injected"}


def readme_markdown(runs: list[Job], stage: str, reference: dict, figures: dict[str, Path],
                    relative_to: Path, digits: int = 2) -> str:
    """README's "What you get" body: the headline table and the figures, all generated."""
    lines = [README_BEGIN, headline_table(group_runs(runs), stage, reference, digits).markdown(), ""]
    for name in ("scenes", "learning_curves", "corruption"):
        if name in figures:
            lines.append(f"![{_CAPTIONS[name]}]({_rel(figures[name], relative_to)})")
    lines += ["", f"Generated by `python experiments/tables.py` on {_dt.date.today().isoformat()}; "
              "the full tables, budgets and git revisions are in experiments/RESULTS.md.",
              README_END]
    return "\n".join(lines) + "\n"


def write_section(path: str | os.PathLike, section: str, begin: str = BEGIN,
                  end: str = END) -> None:
    """Replace the section of `path` between `begin` and `end` (markers included) with
    `section`, else append it; atomically, so a kill leaves the old file."""
    path = Path(path)
    text = path.read_text() if path.exists() else ""
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        tail = rest.split(end, 1)[1]
        text = head + section.rstrip("\n") + tail
    else:
        text = (text.rstrip("\n") + "\n\n" if text.strip() else "") + section
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
