"""The paper's Tables 1, 3, 4 and 5 laid out as in the paper, our rows beside its numbers.

The paper's numbers come from experiments/paper_results.yaml (transcribed from paper.tex with
line references). Tables 1, 4 and 5 are always printed (the paper's numbers alone when no run
fits); the studies of `studies.py` only where runs of that kind exist.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from .aggregate import (
    DASH,
    STAT_NOTE,
    Blocks,
    DataKey,
    block_timing,
    data_key,
    fmt_paper,
    group_runs,
    metric_cells,
    runs_cell,
    seeds_of,
)
from .collect import Job
from .names import (
    BASELINE_RUNS,
    DATASET_NAMES,
    FULL_MODEL_RUNS,
    comparability,
    data_label,
    full_model_name,
    headline_model_name,
    paper_dataset,
    short_label,
)
from .render import FORMATS, Table, render
from .studies import (
    breakdown_tables,
    corruption_tables,
    ethucy_table,
    load_reference,
    other_runs_table,
)

PAPER_RESULTS = Path(__file__).resolve().parent.parent / "paper_results.yaml"
STAGES = ("val", "test")


def load_paper(path: str | os.PathLike | None = None) -> dict:
    """experiments/paper_results.yaml (or `path`): the paper's tables as data."""
    with open(path or PAPER_RESULTS) as f:
        return yaml.safe_load(f)


def _block_k(key: DataKey, paper_k: int) -> int | None:
    """The paper's K where the block has it, else the block's K nearest to it (the larger on a
    tie): Argoverse's [1, 6] against the paper's K = 5 gives 6, not the most-probable-mode K = 1."""
    ks = list(key[2])
    if paper_k in ks:
        return paper_k
    return min(ks, key=lambda k: (abs(k - paper_k), -k)) if ks else None


def table1(blocks: Blocks, paper: dict, stage: str, digits: int) -> list[Table]:
    """Table 1 (map-free comparison): one section per paper data set, our full model and the
    constant-velocity baseline of every data setting with that data set's convention."""
    out = []
    p1 = paper["table1"]
    for pd in ("nuscenes", "argoverse"):
        section = p1[pd]
        metrics = list(section["metrics"])  # ours are named as the paper's: minADE_5, MR_10, ...
        ours = [(k, rows) for k, rows in blocks.items()
                if paper_dataset(k) == pd and (full_model_name(rows) or
                                               any(rows.get(b) for b in BASELINE_RUNS))]
        name = DATASET_NAMES[pd]
        t = Table(f"Table 1 ({name} layout): map-free comparison, {stage} split — paper numbers "
                  f"on real {name}, ours on the data named in each row",
                  ["Method", "Data", *metrics, "Runs"],
                  label=f"tab:ours_{p1['label'].split(':')[-1]}_{pd}")
        for row in section["rows"]:
            method = row["method"] + (f" ({row['pub']})" if row.get("pub") not in (None, "/") else "")
            t.add([method, f"{name} (real; paper)", *(fmt_paper(row.get(m)) for m in metrics), DASH])
        t.rule()
        if not ours:
            t.add(["mfp (ours)", "not run", *([DASH] * len(metrics)), DASH])
            t.notes.append(f"No run with the {name} metric convention was found.")
        for key, rows in ours:
            label = data_label(key, block_timing(rows))
            names = [n for n in (headline_model_name(rows),) if n] + \
                [b for b in BASELINE_RUNS if rows.get(b)]
            for n in names:
                runs = rows[n]
                method = f"mfp (ours, `{n}`)" if n in FULL_MODEL_RUNS else \
                    f"{BASELINE_RUNS[n]} (ours, `{n}`)"
                t.add([method, short_label(key), *metric_cells(runs, stage, metrics, digits),
                       runs_cell(runs)])
            t.notes.append(f"{label}: {comparability(key, stage)}")
        t.notes.append(STAT_NOTE)
        out.append(t)
    return out


_ABLATION_FLAGS = {4: ["Frequency Filter", "Temporal Trends", "TSAM", "SSAM", "Patch Loss"],
                   5: ["Dense attention", "Sparse attention"]}
_ABLATION_TITLES = {4: "Table 4: ablation of the network components",
                    5: "Table 5: attention mechanisms"}


def ablation_table(number: int, blocks: Blocks, paper: dict, stage: str,
                   digits: int) -> list[Table]:
    """Tables 4 and 5: one table per data setting holding any of the table's rows."""
    p = paper[f"table{number}"]
    paper_k = int(p["k"])
    paper_metrics = list(p["metrics"])
    row_names = {r["run_name"] for r in p["rows"]}
    # A block with any of this table's own rows; failing those, the full model's blocks (row 1
    # alone), failing those the paper's numbers with ours empty.
    found = [(k, rows) for k, rows in blocks.items() if any(rows.get(n) for n in row_names - {"mfp"})]
    found = found or [(k, rows) for k, rows in blocks.items() if full_model_name(rows)]
    found = found or [((None, None, (paper_k,)), {})]
    flags = _ABLATION_FLAGS[number]
    out = []
    for key, rows in found:
        k = _block_k(key, paper_k)
        ours_metrics = [m.rsplit("_", 1)[0] + f"_{k}" for m in paper_metrics]
        header = ["ID", "Row", *flags, *(f"{m} (ours)" for m in ours_metrics),
                  *(f"{m} (paper)" for m in paper_metrics), "Runs", "Seeds"]
        if key[0] is None:
            where, note = "no runs found", "No run of this table was found; paper numbers only."
        else:
            where = data_label(key, block_timing(rows))
            note = f"Ours: {where}. {comparability(key, stage, p['dataset'])}"
            where = short_label(key)
        t = Table(f"{_ABLATION_TITLES[number]}, {stage} split — ours on {where}; paper on real "
                  f"{DATASET_NAMES[p['dataset']]}, K = {paper_k}", header,
                  label=f"tab:ours_{p['label'].split(':')[-1]}")
        full = full_model_name(rows)
        for prow in p["rows"]:
            name = prow["run_name"]
            if name == "mfp" and full:
                name = full
            runs = rows.get(name, [])
            label = f"{prow['label']} (`{name}`)"
            if number == 4:
                marks = ["" if prow["removed"] == c else "✓" for c in p["components"]]
            else:
                marks = [_attention_mark(prow["dense"]), _attention_mark(prow["sparse"])]
            ours = metric_cells(runs, stage, ours_metrics, digits) if runs else [DASH] * len(ours_metrics)
            t.add([str(prow["id"]), label, *marks, *ours,
                   *(fmt_paper(prow.get(m)) for m in paper_metrics), runs_cell(runs), seeds_of(runs)])
        for b, desc in BASELINE_RUNS.items():
            if rows.get(b):
                t.rule()
                runs = rows[b]
                t.add(["—", f"{desc} (`{b}`)", *([""] * len(flags)),
                       *metric_cells(runs, stage, ours_metrics, digits),
                       *([DASH] * len(paper_metrics)), runs_cell(runs), seeds_of(runs)])
        t.notes.append(note)
        if k is not None and k != paper_k:
            t.notes.append(f"Our K = {k} (the data setting's), the paper's K = {paper_k}.")
        if number == 5:
            t.notes.append("Row 1 (both ✓) is the proposed selective attention; row 4 (~) is "
                           "the learnable weighted mix of dense and sparse.")
        t.notes.append(STAT_NOTE)
        out.append(t)
    return out


def _attention_mark(v) -> str:
    if v == "weighted":
        return "~"
    return "✓" if v else ""


def _is_under(path: str, directory: str) -> bool:
    """Whether `path` lies inside `directory`, as written or once both are resolved."""
    return str(path).startswith(directory.rstrip("/") + "/") or \
        str(Path(path).resolve()).startswith(str(Path(directory).resolve()) + "/")


def table3(runs: list[Job], blocks: Blocks, paper: dict, digits: int) -> list[Table]:
    """Table 3 (efficiency): our batch-1 latency from `task=bench` beside the paper's rows, with
    the minFDE_6 of the checkpoint that was timed (looked up among the training runs)."""
    benches = [r for r in runs if r["task"] == "bench" and r["bench"]]
    if not benches:
        return []
    p = paper.get("table3") or {}
    t = Table("Table 3: model efficiency — latency of one scene (batch 1) and minFDE_6",
              ["Method", "Category", "Inference time (ms)", "minFDE_6", "Hardware", "Source",
               "Operators / forward (eager, batch 1)", "% of fp32 peak (largest batch)"])
    for row in p.get("rows") or []:
        t.add([row["method"], row.get("category", ""), fmt_paper(row.get("inference_ms")),
               fmt_paper(row.get("minFDE_6")), "not stated in the paper", "paper", DASH, DASH])
    t.rule()
    by_dir = {r["dir"]: r for rows in blocks.values() for rs in rows.values() for r in rs}
    peer_rows: dict[str, list[str]] = {}
    for r in benches:
        b = r["bench"]
        fde = DASH
        ckpt = b.get("checkpoint")
        if ckpt:
            for d, tr in by_dir.items():  # the last training run whose directory holds it
                if _is_under(ckpt, d):
                    v = tr["val"].get("val/minFDE_6")
                    fde = f"{v:.{digits}f} (val, `{tr['run_name']}`, {short_label(data_key(tr))})" \
                        if isinstance(v, (int, float)) else DASH
        eager = b["latency_ms"].get("model[eager]", {})
        cell = _latency_cell(b["latency_ms"].get(b["main_runner"], {}))
        if b["main_runner"] != "model[eager]" and eager.get("1"):
            cell += f"; eager {eager['1']:.2f}"
        hw = f"{b.get('cpu') or 'CPU'}, {b.get('threads')} threads, torch {b.get('torch')}"
        peak = b.get("peak_fraction") or {}
        work = _peak_cell(peak.get(b["main_runner"]), b)
        if b["main_runner"] in peak and b["main_runner"] != "model[eager]" \
                and "model[eager]" in peak:
            work += f"; eager {100 * peak['model[eager]']:.1f} %"
        t.add([f"mfp (ours, `{r['run_name']}`, {b.get('backend')})", "map-free", cell, fde, hw,
               f"`task=bench`, {b.get('mean_agents')} agents/scene",
               str(b["ops"]) if b.get("ops") is not None else DASH, work])
        for name, peer in (b.get("peers") or {}).items():
            if name not in peer_rows:  # one row per peer; each bench's ratios below
                peer_rows[name] = _peer_row(name, peer, b, hw)
            if ratio := _peer_ratio(name, peer, b):
                t.notes.append(ratio)
    for row in peer_rows.values():
        t.add(row)
    t.notes.append("The paper does not state the hardware of its timings; ours are medians of "
                   f"{_protocol(benches)} (mfp/bench) on the CPU named. "
                   "Different hardware: compare orders of magnitude, not the values.")
    return [t]


# the peers `task=bench bench.compare=[peer_<name>]` times beside mfp (mfp/model/peers.py)
PEERS = {"peer_crat_pred": "CRAT-Pred"}


def _latency_cell(lat: dict) -> str:
    """'1.16 (batch 32: 0.74 per scene)' from {batch size: median ms}."""
    cell = f"{lat['1']:.2f}" if lat.get("1") is not None else DASH
    if lat.get("32") is not None:
        cell += f" (batch 32: {lat['32'] / 32:.2f} per scene)"
    return cell


def _peak_cell(fraction, b: dict) -> str:
    """'47.3 % at batch 64', or a dash without a fraction."""
    if not isinstance(fraction, (int, float)):
        return DASH
    return f"{100 * fraction:.1f} % at batch {b.get('largest_batch')}"


def _peer_row(name: str, peer: dict, b: dict, hw: str) -> list[str]:
    """A peer timed in the same process as mfp: its latency, operators and % of peak."""
    return [f"{PEERS.get(name, name)} (rebuilt from its paper, `{name}`, eager, random weights)",
            "map-free", _latency_cell(peer.get("latency_ms") or {}), DASH, hw,
            f"`task=bench` beside mfp, {b.get('mean_agents')} agents/scene",
            str(peer["ops"]) if peer.get("ops") is not None else DASH,
            _peak_cell(peer.get("peak_fraction"), b)]


def _peer_ratio(name: str, peer: dict, b: dict) -> str:
    """'time of mfp (aoti) / CRAT-Pred's: 0.62x at batch 1, ...', per runner and batch size."""
    lat = peer.get("latency_ms") or {}
    parts = []
    for runner in dict.fromkeys([b["main_runner"], "model[eager]"]):
        ours = b["latency_ms"].get(runner, {})
        ratios = [f"{ours[bs] / lat[bs]:.2f}x at batch {bs}"
                  for bs in sorted(lat, key=int) if ours.get(bs) and lat.get(bs)]
        if ratios:
            parts.append(f"mfp ({runner.split('[')[1].rstrip(']')}) / {PEERS.get(name, name)}: "
                         + ", ".join(ratios))
    return ("Time ratios measured side by side in one process (same scenes and threads, "
            "alternating rounds): " + "; ".join(parts) + ".") if parts else ""


def _protocol(benches: list[Job]) -> str:
    """'100 timed forwards in 5 alternating rounds after 10 warm-up ones', as each bench.json's
    config recorded it (a bench from before `bench.rounds` alternated single calls)."""
    def words(iters, warmup, rounds) -> str:
        order = f" in {rounds} alternating rounds" if rounds is not None else ""
        return (f"{iters if iters is not None else '`bench.iters`'} timed forwards{order} after "
                f"{warmup if warmup is not None else '`bench.warmup`'} warm-up ones")

    protocols = dict.fromkeys((r["bench"]["iters"], r["bench"]["warmup"], r["bench"].get("rounds"))
                              for r in benches)
    return " / ".join(words(*p) for p in protocols)


def build_tables(runs: list[Job], paper: dict | None = None, stage: str = "val",
                 fmt: str = "markdown", digits: int = 3,
                 reference: dict | None = None) -> dict[str, str]:
    """{'table1': ..., 'table4': ..., 'table5': ...[, 'table3', 'ethucy', 'corruption',
    'breakdowns', 'other']} rendered in `fmt` ('markdown' or 'latex'); the optional ones only
    where runs of that kind exist."""
    if stage not in STAGES:
        raise ValueError(f"stage must be 'val' or 'test', not {stage!r}")
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be 'markdown' or 'latex', not {fmt!r}")
    paper = paper if paper is not None else load_paper()
    blocks = group_runs(runs)
    tables = {"table1": table1(blocks, paper, stage, digits),
              "table4": ablation_table(4, blocks, paper, stage, digits),
              "table5": ablation_table(5, blocks, paper, stage, digits)}
    reference = reference if reference is not None else load_reference()
    optional = {"table3": table3(runs, blocks, paper, digits),
                "ethucy": ethucy_table(blocks, reference, digits),
                "corruption": corruption_tables(runs, stage, digits),
                "breakdowns": breakdown_tables(blocks, stage, digits),
                "other": other_runs_table(blocks, paper, stage, digits)}
    tables.update({name: ts for name, ts in optional.items() if ts})
    return {name: render(ts, fmt) for name, ts in tables.items()}
