"""Hand-computed cases for `mfp.metrics.functional`, and checks against the official evaluators."""

from __future__ import annotations

import ast
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mfp.metrics import functional as F

DATA = Path(__file__).parent / "data"


def reference_module():
    """`reference_values.py` beside this file (loaded by path: tests are not a package)."""
    spec = importlib.util.spec_from_file_location(
        "mfp_metric_reference_values", Path(__file__).parent / "reference_values.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def traj(*points) -> torch.Tensor:
    return torch.tensor(points, dtype=torch.float64)


# One sample, T = 2, gt moving along x. Mode 0 errs (0, 2.5): ADE 1.25, FDE 2.5, max 2.5.
# Mode 1 errs (3, 0.5): ADE 1.75, FDE 0.5, max 3. The ADE-best and FDE-best modes differ.
GT = traj((1.0, 0.0), (2.0, 0.0))[None]
PRED = torch.stack([traj((1.0, 0.0), (2.0, 2.5)), traj((1.0, 3.0), (2.0, 0.5))])[None]
PROBS = torch.tensor([[0.3, 0.7]], dtype=torch.float64)


def close(value: torch.Tensor, expected: float) -> bool:
    return value.ndim == 0 and math.isclose(float(value), expected, abs_tol=1e-12)


def test_public_api_is_exactly_the_metric_functions():
    assert sorted(F.__all__) == sorted(
        ["min_ade", "min_fde", "miss_rate", "brier_min_fde", "brier_min_ade", "window_min_ade",
         "window_min_fde"])


def test_functional_imports_only_torch():
    tree = ast.parse(Path(F.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module != "__future__":
            imported.add(node.module.split(".")[0])
    assert imported == {"torch"}


def test_nuscenes_min_ade_is_the_independent_minimum():
    assert close(F.min_ade(PRED, GT, 2, best_by="ade"), 1.25)


def test_argoverse_min_ade_is_the_ade_of_the_min_fde_mode():
    assert close(F.min_ade(PRED, GT, 2, best_by="fde"), 1.75)


def test_min_fde():
    assert close(F.min_fde(PRED, GT, 2), 0.5)
    assert close(F.min_fde(PRED, GT, 1), 2.5)


def test_without_probs_the_first_k_modes_count():
    assert close(F.min_ade(PRED, GT, 1), 1.25)
    assert close(F.miss_rate(PRED, GT, 1, mode="endpoint"), 1.0)


def test_with_probs_the_most_probable_modes_count():
    assert close(F.min_ade(PRED, GT, 1, probs=PROBS), 1.75)
    assert close(F.min_fde(PRED, GT, 1, probs=PROBS), 0.5)
    assert close(F.miss_rate(PRED, GT, 1, mode="endpoint", probs=PROBS), 0.0)
    assert close(F.miss_rate(PRED, GT, 1, mode="max", probs=PROBS), 1.0)


def test_miss_rate_conventions_disagree_on_a_mode_that_strays_midway():
    # minFDE 0.5 is an Argoverse hit; both modes exceed 2 m somewhere: a nuScenes miss.
    assert close(F.miss_rate(PRED, GT, 2, mode="endpoint"), 0.0)
    assert close(F.miss_rate(PRED, GT, 2, mode="max"), 1.0)


def test_nuscenes_hit_needs_one_mode_within_threshold_everywhere():
    pred = torch.stack([traj((1.0, 0.0), (2.0, 2.5)), traj((1.0, 1.0), (2.0, 1.0))])[None]
    assert close(F.miss_rate(pred, GT, 2, mode="max"), 0.0)
    assert close(F.miss_rate(pred, GT, 1, mode="max"), 1.0)


def test_brier_min_fde_uses_the_min_fde_mode_probability():
    # min-FDE mode 1 has p = 0.7: 0.5 + 0.3^2.
    assert close(F.brier_min_fde(PRED, PROBS, GT, 2), 0.5 + 0.09)
    assert close(F.brier_min_ade(PRED, PROBS, GT, 2), 1.75 + 0.09)


def test_brier_renormalises_the_top_k_probabilities():
    pred = torch.cat([PRED, traj((9.0, 9.0), (9.0, 9.0))[None, None]], dim=1)
    probs = torch.tensor([[0.2, 0.5, 0.3]], dtype=torch.float64)
    # k = 2 keeps modes 1 (0.5) and 2 (0.3); renormalised p(mode 1) = 0.625.
    assert close(F.brier_min_fde(pred, probs, GT, 2), 0.5 + 0.375**2)
    # k = 1: only mode 1, renormalised to 1.
    assert close(F.brier_min_fde(pred, probs, GT, 1), 0.5)
    # all three: p(mode 1) = 0.5 (they sum to one already).
    assert close(F.brier_min_fde(pred, probs, GT, 3), 0.5 + 0.25)


def test_fde_ties_pick_the_lower_mode_index():
    gt = traj((0.0, 0.0), (0.0, 0.0))[None]
    a = traj((2.0, 0.0), (1.0, 0.0))  # ADE 1.5, FDE 1
    b = traj((0.0, 0.0), (0.0, 1.0))  # ADE 0.5, FDE 1
    probs = torch.tensor([[0.6, 0.4]], dtype=torch.float64)
    assert close(F.min_ade(torch.stack([a, b])[None], gt, 2, best_by="fde"), 1.5)
    assert close(F.min_ade(torch.stack([b, a])[None], gt, 2, best_by="fde"), 0.5)
    assert close(F.brier_min_fde(torch.stack([a, b])[None], probs, gt, 2), 1.0 + 0.4**2)
    assert close(F.brier_min_fde(torch.stack([b, a])[None], probs, gt, 2), 1.0 + 0.4**2)
    # With probs the modes are considered most probable first (argoverse-api iterates over the
    # probability-sorted list), so a tie goes to the more probable mode: a, with p = 0.6.
    flipped = probs.flip(-1)
    assert close(F.brier_min_fde(torch.stack([b, a])[None], flipped, gt, 2), 1.0 + 0.4**2)
    assert close(F.min_ade(torch.stack([b, a])[None], gt, 2, flipped, best_by="fde"), 1.5)


def test_probability_ties_keep_the_lower_mode_index():
    probs = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    assert close(F.min_fde(PRED, GT, 1, probs=probs), 2.5)
    assert close(F.min_fde(PRED.flip(1), GT, 1, probs=probs), 0.5)


def test_exact_hit_gives_zero_errors_and_no_miss():
    pred = torch.stack([GT[0], GT[0] + 5.0])[None]
    probs = torch.tensor([[0.8, 0.2]], dtype=torch.float64)
    assert close(F.min_ade(pred, GT, 2), 0.0)
    assert close(F.min_ade(pred, GT, 2, best_by="fde"), 0.0)
    assert close(F.min_fde(pred, GT, 2), 0.0)
    assert close(F.miss_rate(pred, GT, 2, mode="endpoint"), 0.0)
    assert close(F.miss_rate(pred, GT, 2, mode="max"), 0.0)
    assert close(F.brier_min_fde(pred, probs, GT, 2), 0.2**2)
    assert close(F.brier_min_ade(pred, probs, GT, 2), 0.2**2)


@pytest.mark.parametrize("offset, endpoint_miss, max_miss", [
    (2.0, 0.0, 1.0),        # exactly 2 m: Argoverse hit (> 2), nuScenes miss (>= 2)
    (1.9999, 0.0, 0.0),
    (2.0001, 1.0, 1.0),
])
def test_two_metre_boundary(offset, endpoint_miss, max_miss):
    gt = torch.zeros(1, 3, 2, dtype=torch.float64)
    pred = torch.zeros(1, 1, 3, 2, dtype=torch.float64)
    pred[..., 0] = offset  # every step off by `offset` along x: FDE = max error = offset
    assert close(F.miss_rate(pred, gt, 1, threshold=2.0, mode="endpoint"), endpoint_miss)
    assert close(F.miss_rate(pred, gt, 1, threshold=2.0, mode="max"), max_miss)


def test_boundary_in_float32_at_an_exactly_representable_distance():
    gt = torch.zeros(1, 2, 2)
    pred = torch.tensor([[[[0.0, 0.0], [1.2, 1.6]]]])  # |(1.2, 1.6)| = 2 up to float32 rounding
    exact = torch.tensor([[[[0.0, 0.0], [0.0, -2.0]]]])
    assert float(F.miss_rate(exact, gt, 1, mode="endpoint")) == 0.0
    assert float(F.miss_rate(exact, gt, 1, mode="max")) == 1.0
    assert abs(float(F.min_fde(pred, gt, 1)) - 2.0) < 1e-6


def test_k_larger_than_k_modes_means_all_modes():
    for fn in (lambda k: F.min_ade(PRED, GT, k), lambda k: F.min_ade(PRED, GT, k, best_by="fde"),
               lambda k: F.min_fde(PRED, GT, k, probs=PROBS),
               lambda k: F.miss_rate(PRED, GT, k, mode="max"),
               lambda k: F.brier_min_fde(PRED, PROBS, GT, k),
               lambda k: F.brier_min_ade(PRED, PROBS, GT, k)):
        assert torch.equal(fn(2), fn(10))


def test_returns_the_batch_mean():
    gt = torch.cat([GT, GT])
    pred = torch.cat([PRED, torch.stack([GT[0], GT[0]])[None]])  # second sample: exact hits
    assert close(F.min_fde(pred, gt, 2), (0.5 + 0.0) / 2)
    assert close(F.min_ade(pred, gt, 2), (1.25 + 0.0) / 2)
    assert close(F.miss_rate(pred, gt, 2, mode="max"), 0.5)


def test_valid_mask_averages_over_valid_steps_and_ends_at_the_last_one():
    gt = torch.zeros(1, 4, 2, dtype=torch.float64)
    pred = torch.zeros(1, 1, 4, 2, dtype=torch.float64)
    pred[0, 0, :, 0] = torch.tensor([1.0, 3.0, 5.0, 100.0])
    valid = torch.tensor([[True, False, True, False]])
    assert close(F.min_ade(pred, gt, 1, valid=valid), 3.0)
    assert close(F.min_fde(pred, gt, 1, valid=valid), 5.0)
    assert close(F.miss_rate(pred, gt, 1, mode="max", threshold=6.0, valid=valid), 0.0)
    assert close(F.min_fde(pred, gt, 1, valid=torch.ones(1, 4, dtype=torch.bool)), 100.0)


def test_samples_without_valid_steps_are_left_out_of_the_mean():
    gt = torch.zeros(2, 2, 2, dtype=torch.float64)
    pred = torch.ones(2, 1, 2, 2, dtype=torch.float64)
    pred[1] = 50.0
    valid = torch.tensor([[True, True], [False, False]])
    assert close(F.min_fde(pred, gt, 1, valid=valid), math.sqrt(2.0))


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="gt"):
        F.min_fde(PRED, GT[:, :1], 1)
    with pytest.raises(ValueError, match="mode"):
        F.miss_rate(PRED, GT, 1, mode="final")
    with pytest.raises(ValueError, match="best_by"):
        F.min_ade(PRED, GT, 1, best_by="max")
    with pytest.raises(ValueError, match="k must"):
        F.min_fde(PRED, GT, 0)


# --- official evaluators -------------------------------------------------------------------


def load_reference(name: str) -> tuple[dict[str, torch.Tensor], list[int], dict[str, list]]:
    ref = json.loads((DATA / f"{name}_reference.json").read_text())
    inputs = {k: torch.tensor(v, dtype=torch.float64) for k, v in ref["inputs"].items()}
    return inputs, ref["ks"], ref["values"]


def ours_argoverse(inputs, k) -> dict[str, torch.Tensor]:
    p, g, pr = inputs["pred"], inputs["gt"], inputs["probs"]
    return {
        "minADE": F._per_sample_min_ade(p, g, k, pr, "fde")[0],
        "minFDE": F._per_sample_min_fde(p, g, k, pr)[0],
        "MR": F._per_sample_miss(p, g, k, 2.0, "endpoint", pr)[0],
        "brierFDE": F._per_sample_brier(p, pr, g, k, "fde")[0],
        "brierADE": F._per_sample_brier(p, pr, g, k, "ade")[0],
    }


def ours_nuscenes(inputs, k) -> dict[str, torch.Tensor]:
    p, g, pr = inputs["pred"], inputs["gt"], inputs["probs"]
    return {
        "minADE": F._per_sample_min_ade(p, g, k, pr, "ade")[0],
        "minFDE": F._per_sample_min_fde(p, g, k, pr)[0],
        "MR": F._per_sample_miss(p, g, k, 2.0, "max", pr)[0],
    }


def assert_matches(ours_fn, inputs, ks, values):
    for k in ks:
        for name, got in ours_fn(inputs, k).items():
            want = torch.tensor(values[f"{name}_{k}"], dtype=torch.float64)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-9, msg=f"{name}_{k}")


def test_reference_inputs_cover_the_edge_cases():
    for name in ("argoverse", "nuscenes"):
        _, _, values = load_reference(name)
        # sample 0 exact hit, sample 1 exactly 2 m, sample 3 endpoint just inside 2 m
        assert values["minFDE_" + ("6" if name == "argoverse" else "10")][0] == 0.0
    _, _, av = load_reference("argoverse")
    _, _, ns = load_reference("nuscenes")
    assert av["MR_6"][1] == 0.0 and ns["MR_10"][1] == 1.0
    assert av["MR_6"][3] == 0.0 and ns["MR_10"][3] == 1.0


def test_argoverse_definition_matches_av2_reference_values():
    assert_matches(ours_argoverse, *load_reference("argoverse"))


def test_nuscenes_definition_matches_devkit_reference_values():
    assert_matches(ours_nuscenes, *load_reference("nuscenes"))


def test_public_functions_are_the_mean_of_the_reference_values():
    inputs, _, av = load_reference("argoverse")
    p, g, pr = inputs["pred"], inputs["gt"], inputs["probs"]
    assert math.isclose(float(F.min_ade(p, g, 6, pr, best_by="fde")), np.mean(av["minADE_6"]))
    assert math.isclose(float(F.brier_min_fde(p, pr, g, 6)), np.mean(av["brierFDE_6"]))
    assert math.isclose(float(F.brier_min_ade(p, pr, g, 3)), np.mean(av["brierADE_3"]))
    inputs, _, ns = load_reference("nuscenes")
    p, g, pr = inputs["pred"], inputs["gt"], inputs["probs"]
    assert math.isclose(float(F.min_ade(p, g, 5, pr)), np.mean(ns["minADE_5"]))
    assert math.isclose(float(F.miss_rate(p, g, 5, mode="max", probs=pr)), np.mean(ns["MR_5"]))


def test_argoverse_live_against_av2():
    pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    reference_values = reference_module()
    inputs, values = reference_values.compute("argoverse")
    tensors = {k: torch.from_numpy(v) for k, v in inputs.items()}
    assert_matches(ours_argoverse, tensors, reference_values.SETTINGS["argoverse"]["ks"], values)


def test_nuscenes_live_against_devkit():
    pytest.importorskip("nuscenes.eval.prediction.metrics")
    reference_values = reference_module()
    inputs, values = reference_values.compute("nuscenes")
    tensors = {k: torch.from_numpy(v) for k, v in inputs.items()}
    assert_matches(ours_nuscenes, tensors, reference_values.SETTINGS["nuscenes"]["ks"], values)
