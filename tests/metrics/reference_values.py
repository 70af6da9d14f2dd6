"""Reference values for the metric tests from the official evaluators (optional packages).

Inputs are generated here deterministically with numpy and include the edge cases the
conventions disagree on (exact hits, an error of exactly 2 m, FDE ties). The official
per-mode functions give the values:

- `argoverse`: av2 `motion_forecasting.eval.metrics` (`compute_ade`, `compute_fde`,
  `compute_is_missed_prediction`, `compute_brier_fde/ade(normalize=True)`), composed as
  argoverse-api's `get_displacement_errors_and_miss_rate` does: stable descending sort by
  probability, first `min(k, K)` modes, best mode = first minimum of FDE.
- `nuscenes`: nuscenes-devkit `eval.prediction.metrics` (`MinADEK`, `MinFDEK`, `MissRateTopK`).

`python tests/metrics/reference_values.py nuscenes` (in an environment with nuscenes-devkit, which
pins numpy<2) or `... argoverse` (with av2) rewrites `tests/metrics/data/<name>_reference.json`,
which the tests compare against; the tests also recompute these live when the package imports.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

DATA = Path(__file__).parent / "data"
SETTINGS = {"argoverse": dict(k_modes=6, t=30, ks=[1, 3, 6, 8]),
            "nuscenes": dict(k_modes=10, t=12, ks=[1, 5, 10, 12])}


def make_inputs(k_modes: int, t: int, b: int = 12, seed: int = 0) -> dict[str, np.ndarray]:
    """Predictions [B, K, T, 2], ground truth [B, T, 2], distinct probabilities [B, K]."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0.0, 1.0, (b, t, 2)) + np.array([1.5, 0.0])
    gt = np.round(np.cumsum(steps, axis=1) * 64) / 64
    spread = rng.uniform(0.2, 3.0, (b, k_modes, 1, 1))
    noise = np.cumsum(rng.normal(0.0, 0.4, (b, k_modes, t, 2)), axis=2) * spread
    pred = np.round((gt[:, None] + noise) * 64) / 64
    # 0: mode 2 is an exact hit.
    pred[0, 2] = gt[0]
    # 1: every mode is off by exactly 2 m at every step in one mode, more elsewhere.
    pred[1] = gt[1][None] + np.array([3.0, 0.0])
    pred[1, 4] = gt[1] + np.array([0.0, -2.0])
    # 2: modes 1 and 3 tie on FDE (1 m) with different ADEs.
    pred[2] = gt[2][None] + np.array([5.0, 5.0])
    pred[2, 3] = gt[2] + np.array([1.0, 0.0])
    pred[2, 1] = gt[2] + np.array([0.0, 1.0])
    pred[2, 1, :-1] += np.array([0.5, 0.0])
    # 3: endpoint just inside 2 m, earlier steps far (Argoverse hit, nuScenes miss).
    pred[3] = gt[3][None] + np.array([4.0, 0.0])
    pred[3, 0, -1] = gt[3, -1] + np.array([1.99, 0.0])
    logits = rng.normal(0.0, 1.5, (b, k_modes))
    probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    return {"pred": pred, "gt": gt, "probs": probs}


def argoverse_reference(inputs: dict[str, np.ndarray], ks: list[int]) -> dict[str, list]:
    from av2.datasets.motion_forecasting.eval import metrics as av2m

    out: dict[str, list] = {}
    for k in ks:
        rows = {name: [] for name in ("minADE", "minFDE", "MR", "brierFDE", "brierADE")}
        for pred, gt, probs in zip(inputs["pred"], inputs["gt"], inputs["probs"], strict=True):
            order = np.argsort(-probs, kind="stable")[: min(k, len(probs))]
            trajs, p = pred[order], probs[order]
            fde = av2m.compute_fde(trajs, gt)
            best = int(np.argmin(fde))
            rows["minADE"].append(float(av2m.compute_ade(trajs, gt)[best]))
            rows["minFDE"].append(float(fde[best]))
            rows["MR"].append(float(av2m.compute_is_missed_prediction(trajs, gt, 2.0)[best]))
            rows["brierFDE"].append(float(av2m.compute_brier_fde(trajs, gt, p, normalize=True)[best]))
            rows["brierADE"].append(float(av2m.compute_brier_ade(trajs, gt, p, normalize=True)[best]))
        out.update({f"{name}_{k}": v for name, v in rows.items()})
    return out


def nuscenes_reference(inputs: dict[str, np.ndarray], ks: list[int]) -> dict[str, list]:
    from nuscenes.eval.prediction import metrics as nm
    from nuscenes.eval.prediction.data_classes import Prediction

    aggs = [nm.RowMean()]
    metrics = {"minADE": nm.MinADEK(ks, aggs), "minFDE": nm.MinFDEK(ks, aggs),
               "MR": nm.MissRateTopK(ks, aggs, tolerance=2.0)}
    out: dict[str, list] = {f"{name}_{k}": [] for name in metrics for k in ks}
    for i, (pred, gt, probs) in enumerate(zip(inputs["pred"], inputs["gt"], inputs["probs"], strict=True)):
        prediction = Prediction(f"instance{i}", f"sample{i}", pred, probs)
        for name, metric in metrics.items():
            values = np.asarray(metric(gt, prediction)).reshape(-1)
            for k, v in zip(ks, values, strict=True):
                out[f"{name}_{k}"].append(float(v))
    return out


def compute(which: str) -> tuple[dict[str, np.ndarray], dict[str, list]]:
    cfg = SETTINGS[which]
    inputs = make_inputs(cfg["k_modes"], cfg["t"])
    fn = argoverse_reference if which == "argoverse" else nuscenes_reference
    return inputs, fn(inputs, cfg["ks"])


def main(which: str) -> None:
    inputs, values = compute(which)
    from importlib.metadata import version

    dist = "av2" if which == "argoverse" else "nuscenes-devkit"
    package = f"{dist} {version(dist)}"
    DATA.mkdir(exist_ok=True)
    payload = {"package": package, "numpy": np.__version__, "ks": SETTINGS[which]["ks"],
               "inputs": {k: v.tolist() for k, v in inputs.items()}, "values": values}
    path = DATA / f"{which}_reference.json"
    path.write_text(json.dumps(payload))
    print(f"wrote {path} ({package})")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "nuscenes")
