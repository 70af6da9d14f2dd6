"""Stateful torchmetrics wrappers over `functional.py`, and the per-dataset metric sets.

Each metric keeps a `sum` and a `count` state (float64, `dist_reduce_fx="sum"`), so a value
accumulated over many batches, or over DDP ranks, is the exact sample mean over all of them; the
maths lives in the `_per_sample_*` helpers of `functional.py`, which are what the tests check
against hand-computed values and the official evaluators.

Every metric has the same `update(pred, gt, probs=None, valid=None)` signature ([B, K, T, 2],
[B, T, 2], [B, K], [B, T]), so one `MetricCollection.update` call feeds a whole set;
`GroupedMetric` additionally reads one label keyword [B] (`group=` by default; the training module
passes `maneuver=batch.maneuver` and `agent_type=batch.agent_type[:, 0]`), which the plain
metrics ignore.

`build_metrics` turns off torchmetrics' compute groups: they merge metrics whose states happen to
be equal after the first batch (MR_5 and MR_10 on a batch where both miss equally often), which
would silently report one metric's value under the other's name from then on.
"""

from __future__ import annotations

import hashlib
from abc import abstractmethod
from collections.abc import Callable, Mapping, Sequence
from functools import partial

import torch
from torchmetrics import Metric, MetricCollection

from mfp.metrics import functional as F

__all__ = [
    "MinADE",
    "MinFDE",
    "MissRate",
    "BrierMinFDE",
    "BrierMinADE",
    "GroupedMetric",
    "WindowMinError",
    "ScoreSpread",
    "window_ids",
    "build_metrics",
]

PerSample = Callable[..., tuple[torch.Tensor, torch.Tensor]]


class _SampleMean(Metric):
    """Mean over samples of the per-sample value given by `per_sample_fn()`."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    @abstractmethod
    def per_sample_fn(self) -> PerSample:
        """`fn(pred=, gt=, probs=, valid=) -> (values [B], counts [B] bool)` with this config."""

    def update(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        probs: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
    ) -> None:
        values, counts = self.per_sample_fn()(pred=pred.detach(), gt=gt.detach(), probs=probs,
                                              valid=valid)
        w = counts.to(torch.float64)
        self.sum += (values.to(torch.float64) * w).sum()
        self.count += w.sum()

    def compute(self) -> torch.Tensor:
        return (self.sum / self.count).to(torch.get_default_dtype())


class MinADE(_SampleMean):
    """minADE_k; `best_by="ade"` independent minimum (nuScenes), `"fde"` min-FDE mode (Argoverse)."""

    def __init__(self, k: int, best_by: str = "ade", **kwargs) -> None:
        super().__init__(**kwargs)
        self.k, self.best_by = int(k), best_by

    def per_sample_fn(self) -> PerSample:
        return partial(F._per_sample_min_ade, k=self.k, best_by=self.best_by)


class MinFDE(_SampleMean):
    """minFDE_k."""

    def __init__(self, k: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.k = int(k)

    def per_sample_fn(self) -> PerSample:
        return partial(F._per_sample_min_fde, k=self.k)


class MissRate(_SampleMean):
    """MR_k; `mode="endpoint"` minFDE > threshold (Argoverse), `"max"` max error >= threshold in
    every top-k mode (nuScenes)."""

    def __init__(self, k: int, threshold: float = 2.0, mode: str = "endpoint", **kwargs) -> None:
        super().__init__(**kwargs)
        self.k, self.threshold, self.mode = int(k), float(threshold), mode

    def per_sample_fn(self) -> PerSample:
        return partial(F._per_sample_miss, k=self.k, threshold=self.threshold, mode=self.mode)


class BrierMinFDE(_SampleMean):
    """brier-minFDE_k (needs `probs`)."""

    def __init__(self, k: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.k = int(k)

    def per_sample_fn(self) -> PerSample:
        return partial(F._per_sample_brier, k=self.k, of="fde")


class BrierMinADE(_SampleMean):
    """brier-minADE_k (needs `probs`)."""

    def __init__(self, k: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.k = int(k)

    def per_sample_fn(self) -> PerSample:
        return partial(F._per_sample_brier, k=self.k, of="ade")


class GroupedMetric(Metric):
    """Per-group means of one per-sample metric (`per_sample_fn()` of a metric above), reported
    as `{name}/{group name}`.

    The labels come in the update keyword named by `label` ("group" unless told otherwise), [B]
    long indices into `groups`; samples with a label outside `0..G-1` (such as the -1 of an
    unknown manoeuvre) are left out. Groups that saw no sample are left out of the result rather
    than reported as NaN. An update without that keyword changes nothing, so a collection built
    with groups still works on batches that carry no label.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, per_sample: PerSample, name: str, groups: Sequence[str],
                 label: str = "group", **kwargs) -> None:
        super().__init__(**kwargs)
        if not groups:
            raise ValueError("GroupedMetric needs at least one group name")
        self.per_sample, self.name, self.groups = per_sample, name, tuple(groups)
        self.label = label
        g = len(self.groups)
        self.add_state("sum", torch.zeros(g, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros(g, dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        probs: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        **labels: torch.Tensor | None,
    ) -> None:
        # **labels (not a named argument) so torchmetrics hands every keyword of a collection's
        # update to this metric, and each grouped metric picks its own label out
        group = labels.get(self.label)
        if group is None:
            return
        values, counts = self.per_sample(pred=pred.detach(), gt=gt.detach(), probs=probs,
                                         valid=valid)
        group = group.to(device=values.device, dtype=torch.long).reshape(-1)
        if group.shape[0] != values.shape[0]:
            raise ValueError(f"{self.label} must have one label per sample ({values.shape[0]}), "
                             f"got shape {tuple(group.shape)}")
        known = counts & (group >= 0) & (group < len(self.groups))
        w = known.to(torch.float64)
        idx = group.clamp(0, len(self.groups) - 1)
        self.sum.index_add_(0, idx, values.to(torch.float64) * w)
        self.count.index_add_(0, idx, w)

    def compute(self) -> dict[str, torch.Tensor]:
        dtype = torch.get_default_dtype()
        return {
            f"{self.name}/{g}": (self.sum[i] / self.count[i]).to(dtype)
            for i, g in enumerate(self.groups)
            if self.count[i] > 0
        }


def window_ids(scene_ids: Sequence[str]) -> torch.Tensor:
    """[B] int64 id of each scene's window: the scene id up to its last '/' (ETH/UCY's
    `<file>/<frame>/<pedestrian>` gives `<file>/<frame>`; an id without '/' is its own window).
    A 64-bit hash of that text, so windows split over batches and ranks meet again; two distinct
    windows share an id with probability ~N^2 / 2^64 (below 1e-10 for millions of windows)."""
    def one(sid: str) -> int:
        key = sid.rsplit("/", 1)[0].encode()
        return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little", signed=True)

    return torch.tensor([one(str(s)) for s in scene_ids], dtype=torch.long)


class WindowMinError(Metric):
    """Social-GAN's per-window best-of-k ADE or FDE (`functional.window_min_ade`/`_fde`).

    The per-target errors of every joint sample and the targets' window ids are kept until
    `compute` (cat states, gathered across DDP ranks), because a window's targets may arrive in
    different batches. `update(pred, gt, probs=None, valid=None, window=ids)`; an update without
    `window` (a batch without window labels) changes nothing.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, k: int, of: str = "ade", **kwargs) -> None:
        super().__init__(**kwargs)
        self.k, self.of = int(k), of
        self.add_state("errors", default=[], dist_reduce_fx="cat")
        self.add_state("windows", default=[], dist_reduce_fx="cat")

    def update(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        probs: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        window: torch.Tensor | None = None,
    ) -> None:
        if window is None:
            return
        errors, counts = F._per_window_errors(pred.detach(), gt.detach(), self.k, self.of, probs,
                                              valid)
        window = window.to(device=errors.device, dtype=torch.long).reshape(-1)
        if window.shape[0] != errors.shape[0]:
            raise ValueError(f"window must have one id per sample ({errors.shape[0]}), got shape "
                             f"{tuple(window.shape)}")
        self.errors.append(errors[counts].to(torch.float64))
        self.windows.append(window[counts])

    def compute(self) -> torch.Tensor:
        errors = self.errors if isinstance(self.errors, torch.Tensor) else (
            torch.cat(self.errors) if self.errors else torch.zeros(0, 1, dtype=torch.float64))
        windows = self.windows if isinstance(self.windows, torch.Tensor) else (
            torch.cat(self.windows) if self.windows else torch.zeros(0, dtype=torch.long))
        best, n = F._window_min_sum(errors, windows)
        return (best.sum() / n.sum()).to(torch.get_default_dtype())


CONVENTIONS = ("argoverse", "nuscenes")


class ScoreSpread(Metric):
    """How much the mode probabilities change from scene to scene: the standard deviation over
    scenes of each mode's probability, averaged over the K modes (0 when every scene gets the
    same scores). Not an accuracy metric: a training diagnostic. A network whose outputs no
    longer depend on its input (every scene gets the same K offsets and the same scores) shows
    it as a value near 0 while the trajectory metrics still look plausible.

    update(probs [B, K]); states are float64 sums, reduced over DDP ranks like the others.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, num_modes: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_modes = int(num_modes)
        zeros = torch.zeros(self.num_modes, dtype=torch.float64)
        self.add_state("sum", zeros.clone(), dist_reduce_fx="sum")
        self.add_state("sum_sq", zeros.clone(), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, probs: torch.Tensor) -> None:
        p = probs.detach().to(torch.float64)
        if p.ndim != 2 or p.shape[1] != self.num_modes:
            raise ValueError(f"ScoreSpread({self.num_modes}) expects probs [B, {self.num_modes}], "
                             f"got {tuple(p.shape)}")
        self.sum += p.sum(0)
        self.sum_sq += p.square().sum(0)
        self.count += p.shape[0]

    def compute(self) -> torch.Tensor:
        n = self.count.clamp_min(1.0)
        var = (self.sum_sq / n - (self.sum / n).square()).clamp_min(0.0)
        return var.sqrt().mean().to(torch.get_default_dtype())


def _metric_set(convention: str, ks: Sequence[int]) -> dict[str, Callable[[], _SampleMean]]:
    """Metric name -> constructor for one convention (see `build_metrics`)."""
    out: dict[str, Callable[[], _SampleMean]] = {}
    for k in ks:
        k = int(k)
        if convention == "argoverse":
            out[f"minADE_{k}"] = partial(MinADE, k, best_by="fde")
            out[f"minFDE_{k}"] = partial(MinFDE, k)
            out[f"MR_{k}"] = partial(MissRate, k, mode="endpoint")
            out[f"brierFDE_{k}"] = partial(BrierMinFDE, k)
        elif convention == "nuscenes":
            out[f"minADE_{k}"] = partial(MinADE, k, best_by="ade")
            out[f"minFDE_{k}"] = partial(MinFDE, k)
            out[f"MR_{k}"] = partial(MissRate, k, mode="max")
            out[f"brierFDE_{k}"] = partial(BrierMinFDE, k)
        else:
            raise ValueError(f"unknown metric convention {convention!r}; expected one of "
                             f"{CONVENTIONS} (set it in the dataset config)")
    return out


def build_metrics(
    convention: str,
    ks: Sequence[int],
    prefix: str = "",
    groups: Sequence[str] | Mapping[str, Sequence[str]] | None = None,
    window_metrics: bool = False,
) -> MetricCollection:
    """The metric set of a dataset convention, named like `{prefix}minFDE_6`.

    - `"argoverse"` (K = 6): `minADE_k` of the min-FDE mode, `minFDE_k`, endpoint `MR_k`
      (> 2 m), `brierFDE_k`.
    - `"nuscenes"` (K = 5, 10): independent `minADE_k` and `minFDE_k`, `MR_k` by max pointwise
      error (>= 2 m), and `brierFDE_k` (the Argoverse definition, for the paper's ablation
      table, which reports b-minFDE_5 on nuScenes).

    With `groups`, every metric also gets a breakdown `{prefix}{name}/{group name}`: either one
    list of names (e.g. `mfp.data.batch.MANEUVERS`), fed by `update(..., group=labels)`, or a
    mapping from update keyword to names, e.g. `{"maneuver": MANEUVERS, "agent_type":
    AGENT_TYPES}` fed by `update(..., maneuver=m, agent_type=t)`. Names must not repeat across
    the label sets, since they share one flat namespace (`val/minFDE_6/pedestrian`).
    With `window_metrics`, also Social-GAN's per-window best-of-k, `minADE_{k}_window` and
    `minFDE_{k}_window` (`WindowMinError`), fed by `update(..., window=window_ids(scene_ids))`;
    `minADE_k` / `minFDE_k` stay the per-target minima of the convention.
    Call as `metrics.update(traj, gt, probs=probs, valid=valid, group=labels)`.
    """
    if not ks:
        raise ValueError("ks must list at least one K (e.g. [6] for Argoverse, [5, 10] for nuScenes)")
    makers = _metric_set(convention, ks)
    members: dict[str, Metric] = {name: make() for name, make in makers.items()}
    label_sets = dict(groups) if isinstance(groups, Mapping) else {"group": groups} if groups else {}
    names = [g for gs in label_sets.values() for g in gs]
    if len(names) != len(set(names)):
        raise ValueError(f"group names repeat across label sets {label_sets}; they would "
                         "overwrite each other's breakdowns")
    if window_metrics:
        for k in ks:
            for of, name in (("ade", "minADE"), ("fde", "minFDE")):
                members[f"{name}_{int(k)}_window"] = WindowMinError(int(k), of)
    for label, group_names in label_sets.items():
        for name, make in makers.items():
            members[f"{name}_by_{label}"] = GroupedMetric(make().per_sample_fn(), name,
                                                          group_names, label=label)
    return MetricCollection(members, prefix=prefix or None, compute_groups=False)
