"""Tables of our own studies, printed where runs of that kind exist: per-group breakdowns,
ETH/UCY beside the published numbers, robustness to corrupted histories, and the runs that are
no row of the paper's tables."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

from .aggregate import (
    DASH,
    STAT_NOTE,
    Blocks,
    DataKey,
    aggregate,
    block_order,
    block_timing,
    data_key,
    dedupe,
    fmt_agg,
    in_corruption_study,
    main_k,
    metric_cells,
    n_finished,
    runs_cell,
    seeds_of,
)
from .collect import EVALUATED_TASKS, Job
from .names import (
    AGENT_TYPES,
    BASELINE_RUNS,
    BLOCK_METRICS,
    CORRUPTION_ROWS,
    FULL_MODEL_RUNS,
    MANEUVERS,
    comparability,
    data_label,
    full_and_baselines,
    is_ethucy,
    short_label,
)
from .render import Table

REFERENCE_RESULTS = Path(__file__).resolve().parent.parent / "reference_results.yaml"
ETHUCY_FOLDS = ("eth", "hotel", "univ", "zara1", "zara2")


def load_reference(path: str | os.PathLike | None = None) -> dict:
    """experiments/reference_results.yaml: published ETH/UCY numbers, the av1_real peer."""
    p = Path(path or REFERENCE_RESULTS)
    return (yaml.safe_load(p.read_text()) or {}) if p.is_file() else {}


def breakdown_tables(blocks: Blocks, stage: str, digits: int) -> list[Table]:
    """Per data setting: the full model and the constant-velocity baseline per manoeuvre and per
    target agent type (the `<metric>/<group>` keys of metrics.json)."""
    out = []
    for key, rows in blocks.items():
        k = main_k(key)
        names = full_and_baselines(rows)
        if k is None or not names:
            continue
        metrics = [f"minADE_{k}", f"minFDE_{k}", f"MR_{k}"]
        present = [g for g in (*MANEUVERS, *AGENT_TYPES)
                   if any(aggregate(rows[n], stage, f"{metrics[1]}/{g}")["n"] for n in names)]
        if not present:
            continue
        header = ["Group", *(f"{m} `{n}`" for n in names for m in metrics)]
        t = Table(f"Breakdown by manoeuvre and agent type, {stage} split — {short_label(key)}",
                  header)
        for i, g in enumerate(present):
            if i and g in AGENT_TYPES and present[i - 1] in MANEUVERS:
                t.rule()
            cells = []
            for n in names:
                n_ok = n_finished(rows[n])
                cells += [fmt_agg(aggregate(rows[n], stage, f"{m}/{g}"), n_ok, digits)
                          for m in metrics]
            kind = "agent type" if g in AGENT_TYPES else "manoeuvre"
            t.add([f"{g} ({kind})", *cells])
        t.notes.append(f"{data_label(key, block_timing(rows))}. Manoeuvres are the generator's "
                       "labels on synthetic data and the ground truth's heading change on real "
                       "data (mfp.data.tracks.heading_change_maneuvers); agent type is the "
                       "target's. " + STAT_NOTE)
        out.append(t)
    return out


CorruptionBlocks = dict[DataKey, dict[str, dict[tuple, list[Job]]]]


def corruption_blocks(runs: list[Job]) -> CorruptionBlocks:
    """{data key: {run_name: {(outlier_rate, noise_std): [runs, one per seed]}}} of the
    corruption study's rows, blocks in table order."""
    out: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for r in runs:
        if r["task"] not in EVALUATED_TASKS or not in_corruption_study(r):
            continue
        if r["run_name"] not in CORRUPTION_ROWS:
            continue
        c = r["corruption"]
        out[data_key(r)][r["run_name"]][(c["outlier_rate"], c["noise_std"])].append(r)
    return {key: {n: {lvl: dedupe(rs) for lvl, rs in levels.items()}
                  for n, levels in out[key].items()}
            for key in sorted(out, key=block_order)}


def corruption_tables(runs: list[Job], stage: str, digits: int) -> list[Table]:
    """The full model against `ablation_filter` (and CV) as outliers / noise are injected into
    the observed histories: minFDE_K per level and its change from the clean level."""
    out = []
    for key, rows in corruption_blocks(runs).items():
        names = [n for n in CORRUPTION_ROWS if n in rows]
        levels = sorted({lvl for n in names for lvl in rows[n]})
        metric = f"minFDE_{main_k(key)}"
        header = ["Outlier rate", "Noise std (m)",
                  *(h for n in names for h in (f"{metric} `{n}`", "vs clean"))]
        t = Table(f"Robustness to corrupted histories, {stage} split — {short_label(key)}", header)
        clean = {n: aggregate(rows[n].get((0.0, 0.0), []), stage, metric)["mean"] for n in names}
        for lvl in levels:
            cells = []
            for n in names:
                rs = rows[n].get(lvl, [])
                agg = aggregate(rs, stage, metric)
                cells.append(fmt_agg(agg, n_finished(rs), digits) if rs else DASH)
                base = clean[n]
                cells.append(f"{100 * (agg['mean'] / base - 1):+.1f} %"
                             if agg["mean"] is not None and base else DASH)
            t.add([f"{lvl[0]:g}", f"{lvl[1]:g}", *cells])
        t.notes += [
            "`task=eval` of the trained checkpoints with `eval.corruption.outlier_rate` / "
            "`eval.corruption.noise_std` (mfp/data/corruption.py): spikes of 1-4 m on that "
            "fraction of observed steps, Gaussian noise on every observed step; futures untouched.",
            f"{data_label(key, None)}. " + STAT_NOTE]
        out.append(t)
    return out


ETHUCY_CONVENTIONS = (
    ("", "per pedestrian"),          # minADE_20: Trajectron++ / AgentFormer
    ("_window", "per window"),       # minADE_20_window: Social-GAN's evaluate_model
)


def ethucy_table(blocks: Blocks, reference: dict, digits: int) -> list[Table]:
    """ETH/UCY best-of-K ADE/FDE per fold (the held-out scene: test split) beside the
    published numbers of `reference_results.yaml`, ours in both best-of-K conventions (runs
    written before the per-window metric existed show a dash there)."""
    ref = reference.get("ethucy") or {}
    folds = list(ref.get("folds") or ETHUCY_FOLDS)
    ours = {str(key[0]).removeprefix("ethucy_"): (key, rows) for key, rows in blocks.items()
            if is_ethucy(key)}
    if not ours:
        return []
    k = int(ref.get("k") or 20)
    t = Table(f"ETH/UCY, best-of-{k} ADE / FDE (m) on the held-out scene (test split)",
              ["Method", *(f.upper() for f in folds), "AVG", "Source"])
    for row in ref.get("rows") or []:
        cells = [f"{row['ade'][f]:.2f} / {row['fde'][f]:.2f}" for f in (*folds, "avg")]
        t.add([row["method"], *cells, row.get("source", "")])
    t.rule()
    for (name, label), (suffix, convention) in (
            (model, conv) for model in (("ethucy", "mfp (ours)"),
                                        ("baseline_cv", "constant velocity (ours)"))
            for conv in ETHUCY_CONVENTIONS):
        cells, ades, fdes, runs_note = [], [], [], []
        for f in folds:
            _, rows = ours.get(f, (None, {}))
            rs = rows.get(name, [])
            a = aggregate(rs, "test", f"minADE_{k}{suffix}")
            fd = aggregate(rs, "test", f"minFDE_{k}{suffix}")
            if a["mean"] is None or fd["mean"] is None:
                # a run without the per-window metric predates it; failures show in the other row
                cells.append(DASH if not rs or suffix else "failed")
                continue
            ades.append(a["mean"])
            fdes.append(fd["mean"])
            cells.append(f"{a['mean']:.{digits - 1}f} / {fd['mean']:.{digits - 1}f}")
            runs_note.append(n_finished(rs))
        # the literature's AVG column: the mean over folds, printed only with every fold
        avg = (f"{np.mean(ades):.{digits - 1}f} / {np.mean(fdes):.{digits - 1}f}"
               if len(ades) == len(folds) else DASH)
        t.add([f"{label} (`{name}`){', ' + convention if suffix else ''}", *cells, avg,
               f"this repository, {min(runs_note) if runs_note else 0} run(s) per fold"])
    t.notes += [
        "Published rows are transcribed from the cited tables (experiments/reference_results.yaml); "
        "ours are measured here, with the budget of the runs table. Best-of-20 in two "
        "conventions: ours without a suffix take the minimum over the 20 modes per pedestrian "
        "(`minADE_20`, as Trajectron++ and AgentFormer evaluate); `per window` rows take "
        "Social-GAN's `evaluate_model` aggregation (`minADE_20_window`: the errors of a window's "
        "pedestrians summed per sample, the minimum over samples, divided by the pedestrians), "
        "which is never lower. Compare each published row with the convention its paper used.",
        "The published models train for hours on a GPU; ours trains for the budget stated in the "
        "runs table on 2 CPU cores, so the rows measure different budgets as well as models."]
    return [t]


def other_runs_table(blocks: Blocks, paper: dict, stage: str, digits: int) -> list[Table]:
    """Runs whose run_name is no row of Tables 1, 4 or 5 (a custom sweep, another data set)."""
    known = set(FULL_MODEL_RUNS) | set(BASELINE_RUNS)
    for n in (4, 5):
        known |= {r["run_name"] for r in paper[f"table{n}"]["rows"]}
    out = []
    for key, rows in blocks.items():
        extra = sorted(n for n in rows if n not in known)
        if key[1] not in ("nuscenes", "argoverse"):
            extra = sorted(rows)  # no paper layout for this data: every run is listed here
        if not extra:
            continue
        metrics = [f"{m}_{k}" for k in key[2] for m in (*BLOCK_METRICS, "brierFDE")]
        label = data_label(key, block_timing(rows))
        t = Table(f"Other runs, {stage} split — {label}", ["Run", *metrics, "Runs", "Seeds"])
        for n in extra:
            runs = rows[n]
            t.add([f"`{n}`", *metric_cells(runs, stage, metrics, digits), runs_cell(runs),
                   seeds_of(runs)])
        t.notes += [comparability(key, stage), STAT_NOTE]
        out.append(t)
    return out
