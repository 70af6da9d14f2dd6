"""Displacement metrics of the official evaluators, as pure torch functions.

Shapes: `pred` [B, K, T, 2] (K modes), `gt` [B, T, 2], `probs` [B, K] (mode probabilities, need
not sum to one), optional `valid` [B, T] bool (valid ground-truth steps). Every public function
returns the batch mean as a 0-d tensor; the `_per_sample_*` helpers return the [B] values and a
[B] bool saying which samples count, and are what the stateful metrics in `modules.py` sum.

Shared rules, each checked against the official code:

- **Which modes.** With `probs`, the k most probable modes (a stable descending sort, so equal
  probabilities keep the lower mode index first); without, the first k. `k > K` means all K
  (argoverse-api `min(max_guesses, len(...))`, nuscenes-devkit `desired_number_of_modes`).
- **Ties.** The best mode is the first minimum (`torch.argmin`) in the order the modes are
  considered: the model's order without `probs` (the lower mode index), most probable first with
  them, exactly as argoverse-api's strict `fde < curr_min_fde` loop over its probability-sorted
  list.
- **Argoverse** (argoverse-api `get_displacement_errors_and_miss_rate`, av2
  `motion_forecasting.eval.metrics`): the best mode is the min-FDE mode, and minADE is *that*
  mode's ADE (`min_ade(..., best_by="fde")`); a miss is `minFDE > threshold`, so an endpoint at
  exactly 2 m is a hit (`miss_rate(..., mode="endpoint")`); brier-minFDE is
  `minFDE + (1 - p)^2` with p the probability of the min-FDE mode after the top-k probabilities
  are renormalised to sum to one, and brier-minADE is that mode's ADE plus the same term.
- **nuScenes** (nuscenes-devkit `eval.prediction.metrics`): minADE and minFDE are independent
  minima (`min_ade(..., best_by="ade")`, `min_fde`); a mode misses when its *maximum* pointwise
  error is `>= threshold`, so exactly 2 m is a miss, and a sample misses when every top-k mode
  does (`miss_rate(..., mode="max")`). One known difference: the devkit orders modes with
  `np.flip(argsort(p))`, which puts the *higher* index first among equal probabilities; we keep
  the lower index first (as argoverse-api does). It only matters when probabilities tie exactly.

- **Best-of-K on ETH/UCY, two conventions.** Trajectron++ and AgentFormer take the minimum per
  target pedestrian (`min_ade(..., best_by="ade")`, `min_fde`: the nuScenes functions). Social-GAN's
  `evaluate_model` takes it per window: the errors of a window's pedestrians are summed per
  sample, the minimum over samples is taken, and the sum over windows is divided by the number
  of pedestrians (`window_min_ade`, `window_min_fde`), which is never lower.

`valid` (an mfp extension, not in the official evaluators, whose targets always have full
futures): ADE averages over valid steps, FDE is taken at the last valid step, the max error is
over valid steps, and samples without a valid step are left out of the mean (a batch with none
returns NaN). Without `valid` every step counts, exactly as the official code.
"""

from __future__ import annotations

import torch

__all__ = ["min_ade", "min_fde", "miss_rate", "brier_min_fde", "brier_min_ade", "window_min_ade",
           "window_min_fde"]


def _check(pred: torch.Tensor, gt: torch.Tensor, k: int, probs: torch.Tensor | None) -> None:
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"pred must have shape [B, K, T, 2], got {tuple(pred.shape)}")
    b, _, t, _ = pred.shape
    if tuple(gt.shape) != (b, t, 2):
        raise ValueError(f"gt must have shape {(b, t, 2)} to match pred, got {tuple(gt.shape)}")
    if probs is not None and tuple(probs.shape) != tuple(pred.shape[:2]):
        raise ValueError(f"probs must have shape {tuple(pred.shape[:2])}, got {tuple(probs.shape)}")
    if int(k) < 1:
        raise ValueError(f"k must be at least 1, got {k}")


def _top_k(
    pred: torch.Tensor, k: int, probs: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The k modes that count: [B, k', T, 2] and their renormalised probabilities [B, k']."""
    k = min(int(k), pred.shape[1])
    if probs is None:
        return pred[:, :k], None
    order = torch.sort(probs, dim=-1, descending=True, stable=True).indices[:, :k]
    chosen = pred.gather(1, order[:, :, None, None].expand(-1, -1, *pred.shape[2:]))
    p = probs.gather(1, order)
    return chosen, p / p.sum(-1, keepdim=True)


def _errors(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-mode ADE, FDE, max error [B, K] and which samples have a valid step [B]."""
    dist = torch.linalg.vector_norm(pred - gt[:, None], dim=-1)  # [B, K, T]
    b, _, t = dist.shape
    if valid is None:
        counts = torch.ones(b, dtype=torch.bool, device=pred.device)
        return dist.mean(-1), dist[..., -1], dist.amax(-1), counts
    valid = valid.to(torch.bool)
    if tuple(valid.shape) != (b, t):
        raise ValueError(f"valid must have shape {(b, t)}, got {tuple(valid.shape)}")
    v = valid[:, None, :]
    n = valid.sum(-1)
    ade = (dist * v).sum(-1) / n.clamp_min(1)[:, None]
    steps = torch.arange(t, device=pred.device)
    last = torch.where(valid, steps, -1).amax(-1).clamp_min(0)  # last valid step [B]
    fde = dist.gather(2, last[:, None, None].expand(-1, dist.shape[1], 1)).squeeze(-1)
    max_err = torch.where(v, dist, torch.zeros((), dtype=dist.dtype, device=dist.device)).amax(-1)
    return ade, fde, max_err, n > 0


def _mean(values: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    return values[counts].mean()


def _per_sample_min_ade(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    probs: torch.Tensor | None = None,
    best_by: str = "ade",
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    _check(pred, gt, k, probs)
    if best_by not in ("ade", "fde"):
        raise ValueError(f"best_by must be 'ade' (nuScenes) or 'fde' (Argoverse), got {best_by!r}")
    chosen, _ = _top_k(pred, k, probs)
    ade, fde, _, counts = _errors(chosen, gt, valid)
    if best_by == "ade":
        return ade.amin(-1), counts
    best = fde.argmin(-1, keepdim=True)
    return ade.gather(1, best).squeeze(1), counts


def _per_sample_min_fde(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    probs: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    _check(pred, gt, k, probs)
    chosen, _ = _top_k(pred, k, probs)
    _, fde, _, counts = _errors(chosen, gt, valid)
    return fde.amin(-1), counts


def _per_sample_miss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    threshold: float = 2.0,
    mode: str = "endpoint",
    probs: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    _check(pred, gt, k, probs)
    chosen, _ = _top_k(pred, k, probs)
    _, fde, max_err, counts = _errors(chosen, gt, valid)
    if mode == "endpoint":
        missed = fde.amin(-1) > threshold
    elif mode == "max":
        missed = (max_err >= threshold).all(-1)
    else:
        raise ValueError(f"mode must be 'endpoint' (Argoverse) or 'max' (nuScenes), got {mode!r}")
    return missed.to(pred.dtype), counts


def _per_sample_brier(
    pred: torch.Tensor,
    probs: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    of: str = "fde",
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Brier-minFDE (`of="fde"`) or brier-minADE (`of="ade"`), both on the min-FDE mode."""
    if probs is None:
        raise ValueError("brier metrics need the mode probabilities `probs` [B, K]")
    _check(pred, gt, k, probs)
    chosen, p = _top_k(pred, k, probs)
    ade, fde, _, counts = _errors(chosen, gt, valid)
    best = fde.argmin(-1, keepdim=True)
    err = (fde if of == "fde" else ade).gather(1, best).squeeze(1)
    return err + (1.0 - p.gather(1, best).squeeze(1)) ** 2, counts


def min_ade(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    probs: torch.Tensor | None = None,
    best_by: str = "ade",
    *,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """minADE_k: `best_by="ade"` the independent minimum (nuScenes), `"fde"` the ADE of the
    min-FDE mode (Argoverse)."""
    return _mean(*_per_sample_min_ade(pred, gt, k, probs, best_by, valid))


def min_fde(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    probs: torch.Tensor | None = None,
    *,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """minFDE_k: the smallest endpoint error among the top-k modes (both conventions)."""
    return _mean(*_per_sample_min_fde(pred, gt, k, probs, valid))


def miss_rate(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    threshold: float = 2.0,
    mode: str = "endpoint",
    probs: torch.Tensor | None = None,
    *,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """MR_k: `mode="endpoint"` minFDE > threshold (Argoverse); `"max"` every top-k mode has a
    max pointwise error >= threshold (nuScenes)."""
    return _mean(*_per_sample_miss(pred, gt, k, threshold, mode, probs, valid))


def brier_min_fde(
    pred: torch.Tensor,
    probs: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    *,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """brier-minFDE_k = minFDE + (1 - p)^2, p the renormalised top-k probability of the min-FDE
    mode (Argoverse)."""
    return _mean(*_per_sample_brier(pred, probs, gt, k, "fde", valid))


def brier_min_ade(
    pred: torch.Tensor,
    probs: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    *,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """brier-minADE_k = ADE of the min-FDE mode + (1 - p)^2 (Argoverse)."""
    return _mean(*_per_sample_brier(pred, probs, gt, k, "ade", valid))


def _per_window_errors(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    of: str = "ade",
    probs: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per target and joint sample: ADE or FDE [B, k'] of the top-k modes (their order is the
    sample index), and which targets count [B]; the input of `_window_min_sum`."""
    _check(pred, gt, k, probs)
    if of not in ("ade", "fde"):
        raise ValueError(f"of must be 'ade' or 'fde', got {of!r}")
    chosen, _ = _top_k(pred, k, probs)
    ade, fde, _, counts = _errors(chosen, gt, valid)
    return (ade if of == "ade" else fde), counts


def _window_min_sum(errors: torch.Tensor, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Social-GAN's per-window best-of-K (`evaluate_helper` of its `scripts/evaluate_model.py`):
    per window, the errors of its targets are summed per sample and the minimum over samples is
    taken. errors [N, K], window [N] (any integer ids) -> (minimum sums [W], targets [W])."""
    if errors.ndim != 2 or tuple(window.shape) != (errors.shape[0],):
        raise ValueError(f"expected errors [N, K] and window [N], got {tuple(errors.shape)} and "
                         f"{tuple(window.shape)}")
    ids, inverse = torch.unique(window, return_inverse=True)
    sums = torch.zeros(len(ids), errors.shape[1], dtype=errors.dtype, device=errors.device)
    sums.index_add_(0, inverse, errors)
    counts = torch.zeros(len(ids), dtype=errors.dtype, device=errors.device)
    counts.index_add_(0, inverse, torch.ones_like(errors[:, 0]))
    return sums.amin(-1), counts


def _window_mean(pred, gt, k, window, of, probs, valid) -> torch.Tensor:
    errors, counts = _per_window_errors(pred, gt, k, of, probs, valid)
    best, n = _window_min_sum(errors[counts], window[counts])
    return best.sum() / n.sum()


def window_min_ade(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    window: torch.Tensor,
    probs: torch.Tensor | None = None,
    *,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Social-GAN's best-of-k ADE: sum over windows of min over samples of the summed ADE of the
    window's targets, divided by the number of targets. The j-th mode (the j-th most probable
    with `probs`) of every target of a window is taken as one joint sample, as the j-th draw of
    Social-GAN's generator is. Never below `min_ade(..., best_by="ade")`, the per-target minimum
    (Trajectron++ / AgentFormer), and equal to it for windows of one target. window [B] ids."""
    return _window_mean(pred, gt, k, window, "ade", probs, valid)


def window_min_fde(
    pred: torch.Tensor,
    gt: torch.Tensor,
    k: int,
    window: torch.Tensor,
    probs: torch.Tensor | None = None,
    *,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Social-GAN's best-of-k FDE, the per-window aggregation of `window_min_ade`."""
    return _window_mean(pred, gt, k, window, "fde", probs, valid)
