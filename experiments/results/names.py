"""Which run is which row, and what each data setting is called in the tables.

Every block states the data it was measured on. The paper's numbers are on real nuScenes /
Argoverse; numbers on mfp's synthetic scenes are not comparable to them, only the ordering of
rows within a table is.
"""

from __future__ import annotations

from .aggregate import DataKey
from .collect import Job

# The full model's run_name per data setting (conf/config.yaml: `mfp`; the Table 1 experiments
# set their own): the "full model" / "selective" row of Tables 1, 4 and 5.
FULL_MODEL_RUNS = ("mfp", "synthetic_nuscenes", "nuscenes", "argoverse", "av1_real", "ethucy")
BASELINE_RUNS = {"baseline_cv": "constant-velocity baseline"}
# the corruption study compares these rows as the outlier rate grows (experiments/reproduce.sh)
CORRUPTION_ROWS = ("mfp", "ablation_filter", "baseline_cv")
# mfp.data.batch's label names (repeated so experiments/ needs no torch; a test checks they agree)
MANEUVERS = ("straight", "left_turn", "right_turn", "lane_change_left", "lane_change_right",
             "stationary")
AGENT_TYPES = ("other", "vehicle", "pedestrian", "cyclist", "ego")
DATASET_NAMES = {"nuscenes": "nuScenes", "argoverse": "Argoverse 1", "av2": "Argoverse 2",
                 "synthetic": "synthetic",
                 "av1_real": "av1_real (Argoverse 1 subset, 2,600 train / 400 val)"}
BLOCK_METRICS = ("minADE", "minFDE", "MR")  # Table 1's columns, per K


def full_model_name(rows: dict[str, list[Job]]) -> str | None:
    """The block's full-model row of Tables 4 and 5: the first of FULL_MODEL_RUNS that has runs
    (`mfp` first: the ablation sweeps run the full model with the ablations' budget)."""
    return next((n for n in FULL_MODEL_RUNS if rows.get(n)), None)


def headline_model_name(rows: dict[str, list[Job]]) -> str | None:
    """The block's model of Table 1, the headline and the breakdowns: the data setting's own
    experiment (`av1_real`, the tuned recipe) where it has runs, else `mfp`. On a data setting
    with both, `mfp` is the quick-budget full model of the ablation sweep."""
    own = next((n for n in FULL_MODEL_RUNS if n != "mfp" and rows.get(n)), None)
    return own or full_model_name(rows)


def full_and_baselines(rows: dict[str, list[Job]]) -> list[str]:
    """The headline model of a block (if any) and its baseline rows, in table order."""
    return [n for n in (headline_model_name(rows), *BASELINE_RUNS) if n and rows.get(n)]


def is_ethucy(key: DataKey) -> bool:
    return str(key[0]).startswith("ethucy")


def paper_dataset(key: DataKey) -> str | None:
    """The paper's data set whose table layout a block uses: its metric convention's (none for
    ETH/UCY, which uses the nuScenes metric convention but is no data set of the paper's)."""
    if is_ethucy(key):
        return None
    return key[1] if key[1] in ("nuscenes", "argoverse") else None


def data_label(key: DataKey, timing: dict | None) -> str:
    """What a block was measured on, in words: 'synthetic scenes, Argoverse convention (...)'."""
    source, convention, ks = key
    what = "synthetic scenes (mfp's generator)" if source == "synthetic" else \
        f"{DATASET_NAMES.get(source, source)} (real data)"
    conv = DATASET_NAMES.get(convention, convention)
    detail = []
    if timing and timing.get("dt"):
        detail.append(f"{1.0 / float(timing['dt']):g} Hz, {timing.get('t_hist')} observed + "
                      f"{timing.get('t_fut')} future steps")
    if ks:
        detail.append("K = " + ", ".join(str(k) for k in ks))
    return f"{what}, {conv} timing and metric convention" + (f" ({'; '.join(detail)})" if detail else "")


def short_label(key: DataKey) -> str:
    """The data of a block in a few words, for table cells: 'synthetic, Argoverse 1 conv., K=6'."""
    source, convention, ks = key
    what = "synthetic" if source == "synthetic" else f"{DATASET_NAMES.get(source, source)} (real)"
    k = f", K = {', '.join(str(k) for k in ks)}" if ks else ""
    return f"{what}, {DATASET_NAMES.get(convention, convention)} convention{k}"


def comparability(key: DataKey, stage: str, pd: str | None = None) -> str:
    """Whether a block's numbers can be set against the paper's (on `pd`, default the block's
    convention's data set)."""
    source = key[0]
    pd = pd or paper_dataset(key)
    if pd is None:
        return "The paper reports no numbers for this data."
    name = DATASET_NAMES[pd]
    if source == "synthetic":
        return (f"NOT comparable with the paper's numbers, which are on real {name}: these are "
                "synthetic scenes. Compare the ordering of the rows, not the values.")
    if source == pd:
        return (f"Same data set as the paper (real {name}, our {stage} split; the paper does not "
                "say which split it reports).")
    return (f"Different data from the paper's (ours: {DATASET_NAMES.get(source, source)}, "
            f"paper: real {name}); not comparable.")
