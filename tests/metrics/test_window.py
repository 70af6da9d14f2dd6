"""Social-GAN's per-window best-of-K against a hand-computed example and against its own
`evaluate_helper` (agrimgupta92/sgan, scripts/evaluate_model.py), re-expressed below."""

import math

import pytest
import torch

from mfp.metrics import functional as F
from mfp.metrics.modules import WindowMinError, build_metrics, window_ids


def _one_step(errors):
    """pred [N, K, 1, 2] whose every mode lies `errors[n][k]` metres from a zero ground truth."""
    e = torch.tensor(errors, dtype=torch.float64)
    pred = torch.stack([e, torch.zeros_like(e)], -1)[:, :, None, :]
    return pred, torch.zeros(e.shape[0], 1, 2, dtype=torch.float64)


# window 0: two pedestrians, window 1: one; two samples each
ERRORS = [[1.0, 3.0], [4.0, 1.0], [2.0, 0.5]]
WINDOW = torch.tensor([0, 0, 1])


def test_hand_computed_example():
    pred, gt = _one_step(ERRORS)
    # per window: min(1 + 4, 3 + 1) = 4 and min(2, 0.5) = 0.5, over 3 pedestrians
    assert math.isclose(float(F.window_min_fde(pred, gt, 2, WINDOW)), 4.5 / 3)
    assert math.isclose(float(F.window_min_ade(pred, gt, 2, WINDOW)), 4.5 / 3)
    # per pedestrian (Trajectron++ / AgentFormer): (1 + 1 + 0.5) / 3
    assert math.isclose(float(F.min_fde(pred, gt, 2)), 2.5 / 3)
    # one pedestrian per window: both conventions agree
    alone = torch.tensor([0, 1, 2])
    assert math.isclose(float(F.window_min_fde(pred, gt, 2, alone)), float(F.min_fde(pred, gt, 2)))


def social_gan_evaluate(pred, gt, seq_start_end):
    """The ADE / FDE of Social-GAN's `evaluate`: per sample, `displacement_error(mode='raw')`
    (summed over time) and `final_displacement_error(mode='raw')` per pedestrian; per window
    (start, end) the sum over its pedestrians, minimum over samples; divided by the pedestrians
    (and by pred_len for ADE). pred [S, T, N, 2] (samples, time, pedestrians), gt [T, N, 2]."""
    ade = [torch.linalg.vector_norm(p - gt, dim=-1).sum(0) for p in pred]  # S x [N]
    fde = [torch.linalg.vector_norm(p[-1] - gt[-1], dim=-1) for p in pred]

    def helper(error):
        error = torch.stack(error, 1)  # [N, S]
        total = 0.0
        for start, end in seq_start_end:
            total += float(error[start:end].sum(0).min())
        return total

    n, t = gt.shape[1], gt.shape[0]
    return helper(ade) / (n * t), helper(fde) / n


def test_agrees_with_social_gan_evaluate():
    g = torch.Generator().manual_seed(0)
    sizes = [3, 1, 4, 2]
    n, s, t = sum(sizes), 20, 12
    gt = torch.randn(t, n, 2, generator=g, dtype=torch.float64).cumsum(0)
    samples = gt[None] + 0.7 * torch.randn(s, t, n, 2, generator=g, dtype=torch.float64).cumsum(1)
    bounds = torch.tensor([0, *sizes]).cumsum(0)
    seq_start_end = list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))
    want_ade, want_fde = social_gan_evaluate(samples, gt, seq_start_end)
    pred = samples.permute(2, 0, 1, 3)  # [N, K, T, 2]
    ours_gt = gt.permute(1, 0, 2)
    window = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    assert math.isclose(float(F.window_min_ade(pred, ours_gt, s, window)), want_ade, rel_tol=1e-9)
    assert math.isclose(float(F.window_min_fde(pred, ours_gt, s, window)), want_fde, rel_tol=1e-9)
    # stricter than the per-pedestrian minimum
    assert float(F.window_min_ade(pred, ours_gt, s, window)) > float(F.min_ade(pred, ours_gt, s))


def test_metric_gathers_windows_split_over_batches():
    pred, gt = _one_step(ERRORS)
    ids = window_ids(["zara1/100/7", "zara1/100/9", "zara1/110/7"])
    assert ids[0] == ids[1] != ids[2]
    metric = WindowMinError(2, "fde")
    for i in (2, 0, 1):  # one pedestrian per batch, window 0 split over two batches
        metric.update(pred[i:i + 1], gt[i:i + 1], window=ids[i:i + 1])
    assert math.isclose(float(metric.compute()), 4.5 / 3, rel_tol=1e-6)
    metric.update(pred, gt)  # no window labels: nothing changes
    assert math.isclose(float(metric.compute()), 4.5 / 3, rel_tol=1e-6)


def test_build_metrics_reports_both_conventions():
    pred, gt = _one_step(ERRORS)
    metrics = build_metrics("nuscenes", [2], prefix="val/", window_metrics=True)
    metrics.update(pred.float(), gt.float(), probs=torch.full((3, 2), 0.5),
                   window=torch.tensor([0, 0, 1]))
    out = metrics.compute()
    assert float(out["val/minFDE_2_window"]) == pytest.approx(4.5 / 3)
    assert float(out["val/minFDE_2"]) == pytest.approx(2.5 / 3)
    assert "val/minADE_2_window" in out
    assert "val/minFDE_2_window" not in build_metrics("nuscenes", [2], prefix="val/").keys()


def test_k1_is_the_most_probable_mode_beside_k6():
    """Argoverse's leaderboard K = 1: the errors of the most probable mode, not the first one."""
    pred, gt = _one_step([[3.0, 1.0, 0.2, 5.0, 4.0, 6.0]])
    probs = torch.tensor([[0.1, 0.5, 0.1, 0.1, 0.1, 0.1]])
    metrics = build_metrics("argoverse", [1, 6])
    metrics.update(pred.float(), gt.float(), probs=probs)
    out = metrics.compute()
    assert float(out["minFDE_1"]) == pytest.approx(1.0) and float(out["minFDE_6"]) == pytest.approx(0.2)
    assert float(out["MR_1"]) == 0.0 and float(out["minADE_1"]) == pytest.approx(1.0)
