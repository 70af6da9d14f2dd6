"""The figures of README / RESULTS: the robustness plot (drawn here) and the learning curves and
predicted scenes that runs wrote (copied from them)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from .aggregate import aggregate, data_key, group_runs, main_k
from .collect import Job
from .names import CORRUPTION_ROWS, FULL_MODEL_RUNS, is_ethucy, short_label
from .studies import corruption_blocks


def corruption_plot(runs: list[Job], stage: str, path: str | os.PathLike) -> Path | None:
    """minFDE_K against the outlier rate (noise-free levels) per row, mean ± std over seeds;
    None when no run is part of the corruption study."""
    blocks = corruption_blocks(runs)
    if not blocks:
        return None
    import matplotlib  # heavy, and only this figure needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(blocks), figsize=(4.2 * len(blocks), 3.2), squeeze=False)
    for ax, (key, rows) in zip(axes[0], blocks.items()):
        metric = f"minFDE_{main_k(key)}"
        for n in (n for n in CORRUPTION_ROWS if n in rows):
            pts = sorted((lvl[0], aggregate(rs, stage, metric)) for lvl, rs in rows[n].items()
                         if lvl[1] == 0.0)
            pts = [(x, a) for x, a in pts if a["mean"] is not None]
            if pts:
                ax.errorbar([x for x, _ in pts], [a["mean"] for _, a in pts],
                            yerr=[a["std"] or 0.0 for _, a in pts], marker="o", ms=3,
                            capsize=2, label=n)
        ax.set_xlabel("outlier rate (fraction of observed steps)")
        ax.set_ylabel(f"{stage} {metric} (m)")
        ax.set_title(short_label(key), fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_figures(runs: list[Job], out_dir: str | os.PathLike,
                  stage: str = "val") -> dict[str, Path]:
    """The README / RESULTS figures, generated or copied from the runs into `out_dir`:
    corruption.png (drawn here), learning_curves.png (of the first real-data full-model run,
    else the first synthetic one), scenes.png (of the latest `task=plot` run)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figs: dict[str, Path] = {}
    p = corruption_plot(runs, stage, out_dir / "corruption.png")
    if p:
        figs["corruption"] = p
    full = [r for rows in group_runs(runs).values() for n, rs in rows.items()
            if n in FULL_MODEL_RUNS for r in rs
            if r["status"] == "ok" and r["task"] == "train" and r["learning_curves"]
            and Path(r["learning_curves"]).is_file()]
    full.sort(key=lambda r: (r["data"]["source"] == "synthetic", is_ethucy(data_key(r)),
                             r["seed"] or 0, r["dir"]))
    if full:
        figs["learning_curves"] = _copy(Path(full[0]["learning_curves"]),
                                        out_dir / "learning_curves.png")
    plots = [r for r in runs if r["task"] == "plot" and r["status"] == "ok"
             and any(Path(x).name == "scenes.png" and Path(x).is_file() for x in r["plots"])]
    if plots:
        latest = max(plots, key=lambda r: r["finished"] or 0.0)
        src = next(Path(x) for x in latest["plots"] if Path(x).name == "scenes.png")
        figs["scenes"] = _copy(src, out_dir / "scenes.png")
    return figs


def _copy(src: Path, dst: Path) -> Path:
    shutil.copyfile(src, dst)
    return dst
