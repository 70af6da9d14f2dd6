"""The stateful metrics: accumulation, DDP-style merging, names, conventions, group breakdowns."""

from __future__ import annotations

import math

import pytest
import torch
from torchmetrics.utilities.data import dim_zero_sum

from mfp.metrics import functional as F
from mfp.metrics.modules import (
    BrierMinFDE,
    GroupedMetric,
    MinADE,
    MinFDE,
    MissRate,
    build_metrics,
)

GROUPS = ("straight", "left_turn", "right_turn")


def random_batch(b: int, k: int, t: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    gt = torch.cumsum(torch.randn(b, t, 2, generator=g), dim=1)
    pred = gt[:, None] + torch.randn(b, k, t, 2, generator=g) * torch.rand(b, k, 1, 1, generator=g) * 3
    probs = torch.softmax(torch.randn(b, k, generator=g), dim=-1)
    valid = torch.rand(b, t, generator=g) > 0.1
    valid[:, 0] = True
    group = torch.randint(-1, len(GROUPS), (b,), generator=g)
    return pred, gt, probs, valid, group


def test_argoverse_names():
    metrics = build_metrics("argoverse", [6], prefix="val/")
    pred, gt, probs, _, _ = random_batch(4, 6, 30, 0)
    metrics.update(pred, gt, probs=probs)
    assert set(metrics.compute()) == {"val/minADE_6", "val/minFDE_6", "val/MR_6", "val/brierFDE_6"}


def test_nuscenes_names():
    metrics = build_metrics("nuscenes", [5, 10], prefix="test/")
    pred, gt, probs, _, _ = random_batch(4, 10, 12, 0)
    metrics.update(pred, gt, probs=probs)
    assert set(metrics.compute()) == {f"test/{m}_{k}" for m in ("minADE", "minFDE", "MR", "brierFDE")
                                      for k in (5, 10)}


def test_unknown_convention_names_the_choices():
    with pytest.raises(ValueError, match="argoverse"):
        build_metrics("waymo", [6], "val/")


def test_conventions_follow_their_evaluators():
    # One sample, two modes: mode 0 errs (0, 2.5), mode 1 errs (3, 0.5) (see test_functional).
    gt = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
    pred = torch.tensor([[[[1.0, 0.0], [2.0, 2.5]], [[1.0, 3.0], [2.0, 0.5]]]])
    probs = torch.tensor([[0.3, 0.7]])
    argo = build_metrics("argoverse", [2], "")
    argo.update(pred, gt, probs=probs)
    nusc = build_metrics("nuscenes", [2], "")
    nusc.update(pred, gt, probs=probs)
    a, n = argo.compute(), nusc.compute()
    assert math.isclose(a["minADE_2"], 1.75, rel_tol=1e-6)  # ADE of the min-FDE mode
    assert math.isclose(n["minADE_2"], 1.25, rel_tol=1e-6)  # independent minimum
    assert a["MR_2"] == 0.0 and n["MR_2"] == 1.0
    assert math.isclose(a["brierFDE_2"], 0.59, rel_tol=1e-6)


@pytest.mark.parametrize("convention, k_modes, t, ks", [
    ("argoverse", 6, 30, [1, 6]),
    ("nuscenes", 10, 12, [5, 10]),
])
def test_accumulated_batches_equal_one_big_batch(convention, k_modes, t, ks):
    batches = [random_batch(b, k_modes, t, seed) for seed, b in enumerate((3, 7, 1, 5))]
    many = build_metrics(convention, ks, "val/", groups=GROUPS)
    for pred, gt, probs, valid, group in batches:
        many.update(pred, gt, probs=probs, valid=valid, group=group)
    pred, gt, probs, valid, group = (torch.cat(x) for x in zip(*batches, strict=True))
    one = build_metrics(convention, ks, "val/", groups=GROUPS)
    one.update(pred, gt, probs=probs, valid=valid, group=group)
    got, want = many.compute(), one.compute()
    assert set(got) == set(want) and any("/left_turn" in name for name in got)
    for name in want:
        torch.testing.assert_close(got[name], want[name], rtol=1e-6, atol=1e-6, msg=name)


def test_collection_values_equal_the_functional_core():
    pred, gt, probs, valid, _ = random_batch(9, 6, 30, 4)
    metrics = build_metrics("argoverse", [3], "")
    metrics.update(pred, gt, probs=probs, valid=valid)
    out = metrics.compute()
    torch.testing.assert_close(out["minADE_3"], F.min_ade(pred, gt, 3, probs, "fde", valid=valid))
    torch.testing.assert_close(out["minFDE_3"], F.min_fde(pred, gt, 3, probs, valid=valid))
    torch.testing.assert_close(out["MR_3"], F.miss_rate(pred, gt, 3, 2.0, "endpoint", probs, valid=valid))
    torch.testing.assert_close(out["brierFDE_3"], F.brier_min_fde(pred, probs, gt, 3, valid=valid))


def test_states_merge_by_sum_as_under_ddp():
    """Two ranks' states reduced with each state's dist_reduce_fx give the whole-data value."""
    pred, gt, probs, valid, group = random_batch(12, 6, 30, 5)
    for make in (lambda: MinADE(6, best_by="fde"), lambda: MinFDE(6), lambda: MissRate(6, mode="max"),
                 lambda: BrierMinFDE(6), lambda: GroupedMetric(MinFDE(6).per_sample_fn(), "minFDE_6", GROUPS)):
        whole, rank0, rank1 = make(), make(), make()
        assert all(fx is dim_zero_sum for fx in whole._reductions.values())
        kw = {"group": group} if isinstance(whole, GroupedMetric) else {}
        whole.update(pred, gt, probs=probs, valid=valid, **kw)
        for rank, sl in ((rank0, slice(0, 5)), (rank1, slice(5, None))):
            rank.update(pred[sl], gt[sl], probs=probs[sl], valid=valid[sl],
                        **{k: v[sl] for k, v in kw.items()})
        rank0.merge_state(rank1)
        got, want = rank0.compute(), whole.compute()
        if isinstance(want, dict):
            assert set(got) == set(want)
            for name in want:
                torch.testing.assert_close(got[name], want[name])
        else:
            torch.testing.assert_close(got, want)


def test_metrics_with_equal_first_states_are_not_merged():
    # On the first batch MR_5 == MR_10 (every mode misses); a merged compute group would then
    # report MR_5 for MR_10 forever after.
    gt = torch.zeros(2, 12, 2)
    far = torch.full((2, 10, 12, 2), 10.0)
    metrics = build_metrics("nuscenes", [5, 10], "")
    metrics.update(far, gt, probs=torch.full((2, 10), 0.1))
    near = far.clone()
    near[:, 7] = 0.0  # only mode 7 hits; with equal probabilities the top 5 are modes 0..4
    metrics.update(near, gt, probs=torch.full((2, 10), 0.1))
    out = metrics.compute()
    assert float(out["MR_5"]) == 1.0
    assert float(out["MR_10"]) == 0.5


def test_group_breakdown_values_names_and_unknown_labels():
    pred, gt, probs, _, _ = random_batch(6, 6, 30, 6)
    group = torch.tensor([0, 1, 1, -1, 0, 1])  # nobody turns right; one unknown
    metric = GroupedMetric(MinFDE(6).per_sample_fn(), "minFDE_6", GROUPS)
    metric.update(pred, gt, probs=probs, group=group)
    out = metric.compute()
    assert set(out) == {"minFDE_6/straight", "minFDE_6/left_turn"}
    for i, name in enumerate(GROUPS[:2]):
        sel = group == i
        torch.testing.assert_close(out[f"minFDE_6/{name}"], F.min_fde(pred[sel], gt[sel], 6, probs[sel]))


def test_group_breakdown_through_the_collection_with_prefix():
    pred, gt, probs, _, _ = random_batch(4, 6, 30, 7)
    metrics = build_metrics("argoverse", [6], "val/", groups=GROUPS)
    metrics.update(pred, gt, probs=probs, group=torch.tensor([1, 1, 1, 1]))
    out = metrics.compute()
    assert {"val/minFDE_6/left_turn", "val/MR_6/left_turn", "val/brierFDE_6/left_turn",
            "val/minADE_6/left_turn"} <= set(out)
    torch.testing.assert_close(out["val/minFDE_6/left_turn"], out["val/minFDE_6"])
    assert "val/minFDE_6/straight" not in out


def test_collection_with_groups_works_without_group_labels():
    pred, gt, probs, _, _ = random_batch(4, 6, 30, 8)
    metrics = build_metrics("argoverse", [6], "val/", groups=GROUPS)
    metrics.update(pred, gt, probs=probs)
    assert set(metrics.compute()) == {"val/minADE_6", "val/minFDE_6", "val/MR_6", "val/brierFDE_6"}


def test_reset_clears_the_states():
    pred, gt, probs, _, _ = random_batch(4, 6, 30, 9)
    metric = MinFDE(6)
    metric.update(pred + 100.0, gt, probs=probs)
    metric.reset()
    metric.update(pred, gt, probs=probs)
    torch.testing.assert_close(metric.compute(), F.min_fde(pred, gt, 6, probs))


def test_brier_metric_needs_probabilities():
    pred, gt, _, _, _ = random_batch(2, 6, 30, 10)
    with pytest.raises(ValueError, match="probs"):
        BrierMinFDE(6).update(pred, gt)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_metrics_on_cuda_equal_cpu():
    pred, gt, probs, valid, group = random_batch(8, 6, 30, 11)
    cpu = build_metrics("argoverse", [6], "val/", groups=GROUPS)
    cpu.update(pred, gt, probs=probs, valid=valid, group=group)
    gpu = build_metrics("argoverse", [6], "val/", groups=GROUPS).to("cuda")
    gpu.update(pred.cuda(), gt.cuda(), probs=probs.cuda(), valid=valid.cuda(), group=group.cuda())
    want, got = cpu.compute(), gpu.compute()
    assert set(got) == set(want)
    for name in want:
        torch.testing.assert_close(got[name].cpu(), want[name], rtol=1e-5, atol=1e-5)


def test_two_label_sets_give_separate_breakdowns_in_one_collection():
    """The training module's setup: manoeuvre and agent-type breakdowns side by side, each fed
    by its own update keyword; names share one flat namespace and must not repeat."""
    pred, gt, probs, _, _ = random_batch(6, 6, 30, 8)
    maneuver = torch.tensor([0, 0, 1, 1, 1, -1])
    agent_type = torch.tensor([1, 2, 2, 2, 1, 1])  # vehicle, pedestrian
    groups = {"maneuver": GROUPS, "agent_type": ("other", "vehicle", "pedestrian")}
    metrics = build_metrics("argoverse", [6], "val/", groups=groups)
    metrics.update(pred, gt, probs=probs, maneuver=maneuver, agent_type=agent_type)
    out = metrics.compute()
    for labels, names in ((maneuver, GROUPS), (agent_type, groups["agent_type"])):
        for i, name in enumerate(names):
            sel = labels == i
            if sel.any():
                torch.testing.assert_close(out[f"val/minFDE_6/{name}"],
                                           F.min_fde(pred[sel], gt[sel], 6, probs[sel]))
            else:
                assert f"val/minFDE_6/{name}" not in out
    with pytest.raises(ValueError, match="repeat"):
        build_metrics("argoverse", [6], "val/", groups={"a": ("x", "y"), "b": ("y",)})


def test_score_spread_is_the_mean_std_of_each_modes_probability():
    from mfp.metrics.modules import ScoreSpread
    torch.manual_seed(0)
    probs = torch.randn(40, 6).softmax(-1)
    whole = ScoreSpread(6)
    whole.update(probs)
    want = probs.double().std(0, unbiased=False).mean()
    torch.testing.assert_close(whole.compute().double(), want, rtol=1e-6, atol=1e-9)
    # accumulated over batches (or ranks: the states are sums) it is the same number
    parts = ScoreSpread(6)
    for chunk in probs.split(7):
        parts.update(chunk)
    torch.testing.assert_close(parts.compute(), whole.compute())
    same = ScoreSpread(6)
    same.update(probs[:1].expand(30, -1))
    assert same.compute() < 1e-6  # every scene scored alike


def test_score_spread_refuses_another_mode_count():
    from mfp.metrics.modules import ScoreSpread
    with pytest.raises(ValueError, match=r"probs \[B, 6\]"):
        ScoreSpread(6).update(torch.rand(4, 5))
