"""Losses: WTA regression, classification, the patch-level structural loss and the total."""

from __future__ import annotations

import math

import pytest
import torch

from mfp.losses import (
    TrajectoryLoss,
    best_mode,
    classification_loss,
    patch_size,
    patch_structural_loss,
    regression_loss,
    velocity_targets,
)


def smooth_future(b: int, t: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    speed = 2 + 8 * torch.rand(b, 1, 1, generator=g)
    curve = torch.randn(b, 1, 1, generator=g) * 0.1
    s = torch.arange(1, t + 1, dtype=torch.float32)[None, :, None]
    return torch.cat([speed * s * 0.5, curve * (s * 0.5) ** 2 * speed], dim=-1)


def full_mask(b: int, t: int) -> torch.Tensor:
    return torch.ones(b, t, dtype=torch.bool)


def finite_grad(x: torch.Tensor) -> bool:
    return x.grad is not None and bool(torch.isfinite(x.grad).all())


# --- best mode ------------------------------------------------------------------------------


def test_best_mode_is_the_smallest_mean_displacement_over_valid_steps():
    fut = torch.zeros(1, 3, 2)
    traj = torch.zeros(1, 2, 3, 2)
    traj[0, 0, 2] = 100.0  # mode 0 is far only at step 2
    traj[0, 1] = 1.0  # mode 1 is off by sqrt(2) everywhere
    assert best_mode(traj, fut, full_mask(1, 3)).item() == 1
    assert best_mode(traj, fut, torch.tensor([[True, True, False]])).item() == 0


def test_best_mode_ties_pick_the_lower_index():
    fut = torch.zeros(1, 2, 2)
    traj = torch.zeros(1, 3, 2, 2)
    traj[0, 0] = 5.0
    traj[0, 1, :, 0] = 1.0
    traj[0, 2, :, 1] = 1.0  # modes 1 and 2 tie
    assert best_mode(traj, fut, full_mask(1, 2)).item() == 1


def test_regression_gradient_reaches_only_the_best_mode():
    fut = smooth_future(3, 12)
    traj = (fut[:, None] + torch.randn(3, 4, 12, 2)).requires_grad_()
    loss = TrajectoryLoss(alpha=1.0, beta=0.0, gamma=0.0)
    loss({"traj": traj, "logits": torch.zeros(3, 4)}, fut, full_mask(3, 12))["loss"].backward()
    best = best_mode(traj, fut, full_mask(3, 12))
    touched = traj.grad.abs().sum(dim=(2, 3)) > 0
    assert torch.equal(touched, torch.nn.functional.one_hot(best, 4).bool())


# --- regression -----------------------------------------------------------------------------


def test_velocity_targets_are_finite_differences_from_the_origin():
    fut = torch.tensor([[[1.0, 0.0], [3.0, 1.0], [6.0, 1.0]]])
    vel, ok = velocity_targets(fut, full_mask(1, 3), dt=0.5)
    torch.testing.assert_close(vel, torch.tensor([[[2.0, 0.0], [4.0, 2.0], [6.0, 0.0]]]))
    assert ok.all()
    _, ok = velocity_targets(fut, torch.tensor([[True, False, True]]), dt=0.5)
    assert ok.tolist() == [[True, False, False]]


def test_smooth_l1_hand_computed():
    gt = torch.zeros(1, 2, 2)
    pred = torch.tensor([[[0.5, 0.0], [3.0, 0.0]]])
    # smooth-L1 (beta 1): 0.5 * 0.5^2 = 0.125 at step 0, 3 - 0.5 = 2.5 at step 1; mean over steps.
    got = regression_loss(pred, gt, full_mask(1, 2))
    assert math.isclose(float(got), (0.125 + 2.5) / 2, rel_tol=1e-6)
    # a masked step does not count
    got = regression_loss(pred, gt, torch.tensor([[True, False]]))
    assert math.isclose(float(got), 0.125, rel_tol=1e-6)


def test_laplace_nll_is_minimal_at_the_exact_position():
    gt = smooth_future(2, 12)
    b = torch.full((2, 12, 2), 0.25)
    pred = gt.clone().requires_grad_()
    at_gt = regression_loss(pred, gt, full_mask(2, 12), "laplace", scale=b)
    at_gt.backward()
    assert math.isclose(at_gt.item(), 2 * math.log(2 * 0.25), rel_tol=1e-6)  # two axes
    assert float(pred.grad.abs().max()) == 0.0
    off = regression_loss(gt + 0.1, gt, full_mask(2, 12), "laplace", scale=b)
    assert math.isclose(float(off), 2 * (math.log(0.5) + 0.1 / 0.25), rel_tol=1e-5)


def test_laplace_without_scale_names_the_missing_output():
    fut = smooth_future(2, 12)
    loss = TrajectoryLoss(reg_type="laplace", gamma=0.0)
    with pytest.raises(ValueError, match="'scale'"):
        loss({"traj": fut[:, None].repeat(1, 3, 1, 1), "logits": torch.zeros(2, 3)}, fut, full_mask(2, 12))


def test_velocity_output_without_dt_raises():
    fut = smooth_future(2, 12)
    out = {"traj": fut[:, None], "vel": fut[:, None], "logits": torch.zeros(2, 1)}
    with pytest.raises(ValueError, match="dt"):
        TrajectoryLoss()(out, fut, full_mask(2, 12))


# --- classification -------------------------------------------------------------------------


def test_cross_entropy_against_the_best_mode_hand_computed():
    logits = torch.tensor([[0.0, math.log(3.0)]])
    got = classification_loss(logits, torch.tensor([1]), torch.tensor([True]))
    assert math.isclose(float(got), -math.log(0.75), rel_tol=1e-6)


def test_soft_targets_reach_their_minimum_at_the_target_distribution():
    disp = torch.tensor([[1.0, 2.0, 4.0]])
    q = torch.softmax(-disp / 2.0, -1)
    logits = q.log().clone().requires_grad_()
    got = classification_loss(logits, torch.tensor([0]), torch.tensor([True]), disp, soft_temperature=2.0)
    got.backward()
    entropy = float(-(q * q.log()).sum())
    assert math.isclose(got.item(), entropy, rel_tol=1e-5)
    assert float(logits.grad.abs().max()) < 1e-6


def test_samples_without_a_future_are_left_out_of_classification():
    logits = torch.tensor([[0.0, 0.0], [5.0, -5.0]])
    got = classification_loss(logits, torch.tensor([0, 1]), torch.tensor([True, False]))
    assert math.isclose(float(got), math.log(2.0), rel_tol=1e-6)


# --- patch sizes ----------------------------------------------------------------------------


@pytest.mark.parametrize("t_f, expected", [(12, (6, 3)), (30, (15, 7)), (60, (24, 12)),
                                           (5, (2, 1)), (6, (3, 1)), (2, (2, 1))])
def test_adaptive_patch_size_for_smooth_futures(t_f, expected):
    fut = smooth_future(4, t_f)
    assert patch_size(t_f, gt=fut, gt_mask=full_mask(4, t_f)) == expected


def test_adaptive_patch_size_follows_the_dominant_frequency_with_guards():
    t = torch.arange(12, dtype=torch.float32)
    wave = lambda f: torch.stack([torch.cos(2 * math.pi * f * t / 12)] * 2, -1)[None]  # noqa: E731
    assert patch_size(12, gt=wave(2), gt_mask=full_mask(1, 12)) == (3, 1)
    assert patch_size(12, gt=wave(3), gt_mask=full_mask(1, 12)) == (2, 1)
    # f* = 4 gives p = 1 and stride 0 in the reference, which crashes unfold: guarded to (2, 1).
    assert patch_size(12, gt=wave(4), gt_mask=full_mask(1, 12)) == (2, 1)


def test_fixed_patch_size_guards():
    assert patch_size(12, patch_len=6) == (6, 3)
    assert patch_size(12, patch_len=4, patch_stride=2) == (4, 2)
    assert patch_size(12, patch_len=1) == (2, 1)
    assert patch_size(12, patch_len=3, patch_stride=0) == (3, 1)
    assert patch_size(12, patch_len=50) == (12, 6)


# --- patch loss values ----------------------------------------------------------------------


def zig(t: int) -> torch.Tensor:
    """x alternates -1, 1 (every 2-step patch has mean 0); y is 0."""
    x = torch.tensor([(-1.0) ** (i + 1) for i in range(t)])
    return torch.stack([x, torch.zeros(t)], -1)[None]


def test_patch_mean_term_is_the_centroid_offset_in_scaled_units():
    gt = smooth_future(1, 12)
    pred = gt + torch.tensor([3.0, 0.0])
    out = patch_structural_loss(pred, gt, full_mask(1, 12), scale=(3.0, 1.0), patch_len=6)
    assert math.isclose(out["patch_mean"].item(), (1.0 + 0.0) / 2, rel_tol=1e-5)
    assert abs(out["patch_var"].item()) < 1e-6  # softmax ignores a shift
    assert abs(out["patch_corr"].item()) < 1e-5


def test_patch_variance_term_is_kl_of_softmaxed_patches():
    gt = zig(4)
    pred = 2 * gt  # same shape and mean, twice the swing
    out = patch_structural_loss(pred, gt, full_mask(1, 4), patch_len=2, patch_stride=2)
    p = [1 / (1 + math.e**2), math.e**2 / (1 + math.e**2)]
    q = [1 / (1 + math.e**4), math.e**4 / (1 + math.e**4)]
    kl = sum(pi * math.log(pi / qi) for pi, qi in zip(p, q, strict=True))
    assert math.isclose(out["patch_var"].item(), kl / 2, rel_tol=1e-5)  # y axis contributes 0
    assert abs(out["patch_mean"].item()) < 1e-7
    assert abs(out["patch_corr"].item()) < 1e-5


def test_patch_correlation_term_is_two_for_anti_correlated_patches():
    gt = zig(4)
    out = patch_structural_loss(-gt, gt, full_mask(1, 4), patch_len=2, patch_stride=2)
    assert math.isclose(out["patch_corr"].item(), (2.0 + 0.0) / 2, rel_tol=1e-4)
    total = out["patch_corr"] + out["patch_var"] + out["patch_mean"]
    torch.testing.assert_close(out["patch"], total)


def test_a_patch_with_a_missing_step_does_not_count():
    gt = smooth_future(2, 12)
    pred = (gt + torch.randn(2, 12, 2)).requires_grad_()
    mask = full_mask(2, 12)
    mask[:, 11] = False  # patches [0:6], [3:9] remain of [0:6], [3:9], [6:12]
    out = patch_structural_loss(pred, gt, mask, patch_len=6, patch_stride=3)
    ref = patch_structural_loss(pred[:, :9], gt[:, :9], full_mask(2, 9), patch_len=6, patch_stride=3)
    torch.testing.assert_close(out["patch"], ref["patch"])
    out["patch"].backward()
    assert float(pred.grad[:, 9:].abs().max()) == 0.0


def test_cover_tail_adds_a_patch_ending_at_the_last_step():
    gt = smooth_future(1, 30)
    pred = gt.clone()
    pred[:, 29] += 5.0  # only the last step is wrong; p = 15, s = 7 leaves it uncovered
    plain = patch_structural_loss(pred, gt, full_mask(1, 30), patch_len=15)
    tail = patch_structural_loss(pred, gt, full_mask(1, 30), patch_len=15, cover_tail=True)
    assert plain["patch"].item() < 1e-5 < tail["patch"].item()


# --- exact hits and degenerate inputs -------------------------------------------------------


@pytest.mark.parametrize("kind", ["smooth", "constant", "zeros"])
def test_patch_loss_is_zero_with_zero_gradient_at_an_exact_hit(kind):
    gt = {"smooth": smooth_future(3, 12), "constant": torch.full((3, 12, 2), 7.0),
          "zeros": torch.zeros(3, 12, 2)}[kind]
    pred = gt.clone().requires_grad_()
    out = patch_structural_loss(pred, gt, full_mask(3, 12), scale=(5.0, 2.0))
    out["patch"].backward()
    for name in ("patch", "patch_corr", "patch_var", "patch_mean"):
        assert abs(out[name].item()) < 1e-6, name
    assert finite_grad(pred) and float(pred.grad.abs().max()) < 1e-4


@pytest.mark.parametrize("case", ["constant_gt", "constant_pred", "both_constant_apart",
                                  "single_step", "two_steps", "no_valid_step", "stride_one_pairs"])
def test_patch_loss_is_finite_with_finite_gradients_on_degenerate_inputs(case):
    t = {"single_step": 1, "two_steps": 2}.get(case, 12)
    gt = smooth_future(2, t)
    pred = gt + torch.randn(2, t, 2)
    mask = full_mask(2, t)
    kw = {}
    if case == "constant_gt":
        gt = torch.full_like(gt, 3.0)
    elif case == "constant_pred":
        pred = torch.zeros_like(gt)
    elif case == "both_constant_apart":
        gt, pred = torch.full_like(gt, 3.0), torch.full_like(gt, -1.0)
    elif case == "no_valid_step":
        mask[:] = False
    elif case == "stride_one_pairs":
        kw = dict(patch_len=1, patch_stride=0)  # guarded to p = 2, s = 1
    pred = pred.requires_grad_()
    out = patch_structural_loss(pred, gt, mask, **kw)
    out["patch"].backward()
    assert all(torch.isfinite(v) for v in out.values())
    assert finite_grad(pred)
    if case in ("single_step", "no_valid_step"):
        assert out["patch"].item() == 0.0 and float(pred.grad.abs().max()) == 0.0


def test_patch_loss_runs_in_float32_for_half_precision_inputs():
    gt = smooth_future(2, 12).to(torch.bfloat16)
    pred = torch.zeros_like(gt).requires_grad_()
    out = patch_structural_loss(pred, gt, full_mask(2, 12), scale=(5.0, 2.0))
    out["patch"].backward()
    assert out["patch"].dtype == torch.float32 and torch.isfinite(out["patch"])
    assert finite_grad(pred)


def test_patch_loss_decreases_under_gradient_descent_on_a_toy_fit():
    torch.manual_seed(0)
    gt = smooth_future(4, 12)
    pred = torch.nn.Parameter(gt + torch.randn_like(gt) * 3.0)
    opt = torch.optim.Adam([pred], lr=0.1)
    losses = []
    for _ in range(100):
        opt.zero_grad()
        loss = patch_structural_loss(pred, gt, full_mask(4, 12), scale=(10.0, 2.0))["patch"]
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.2 * losses[0]


# --- the total ------------------------------------------------------------------------------


def model_output(fut: torch.Tensor, k: int = 3, noise: float = 1.0, seed: int = 0, dt: float = 0.5):
    g = torch.Generator().manual_seed(seed)
    b, t, _ = fut.shape
    traj = fut[:, None] + noise * torch.randn(b, k, t, 2, generator=g)
    vel = velocity_targets(fut, full_mask(b, t), dt)[0][:, None] + noise * torch.randn(b, k, t, 2, generator=g)
    logits = torch.randn(b, k, generator=g)
    return {"traj": traj.requires_grad_(), "vel": vel.requires_grad_(), "logits": logits.requires_grad_()}


def test_total_is_the_weighted_sum_and_every_term_is_reported():
    fut = smooth_future(4, 12)
    out = model_output(fut)
    loss = TrajectoryLoss(alpha=2.0, beta=0.5, gamma=3.0, dt=0.5, scale=(10.0, 2.0))
    terms = loss(out, fut, full_mask(4, 12))
    assert set(terms) == {"loss", "reg", "cls", "patch", "reg_pos", "reg_vel",
                          "patch_corr", "patch_var", "patch_mean"}
    torch.testing.assert_close(terms["loss"], 2.0 * terms["reg"] + 0.5 * terms["cls"] + 3.0 * terms["patch"])
    torch.testing.assert_close(terms["reg"], terms["reg_pos"] + terms["reg_vel"])
    terms["loss"].backward()
    assert all(finite_grad(out[key]) for key in ("traj", "vel", "logits"))


def test_gamma_zero_reports_the_patch_term_without_using_it():
    fut = smooth_future(4, 12)
    out = model_output(fut)
    terms = TrajectoryLoss(gamma=0.0, dt=0.5)(out, fut, full_mask(4, 12))
    assert terms["patch"].item() > 0 and not terms["patch"].requires_grad
    torch.testing.assert_close(terms["loss"], terms["reg"] + terms["cls"])


def test_losses_reach_their_minimum_at_an_exact_prediction():
    fut = smooth_future(4, 12)
    vel = velocity_targets(fut, full_mask(4, 12), 0.5)[0]
    traj = torch.stack([fut, fut + 4.0, fut - 4.0], dim=1).requires_grad_()
    logits = torch.tensor([[30.0, 0.0, 0.0]] * 4, requires_grad=True)
    out = {"traj": traj, "vel": torch.stack([vel, vel + 1, vel - 1], 1), "logits": logits}
    terms = TrajectoryLoss(dt=0.5, scale=(10.0, 2.0))(out, fut, full_mask(4, 12))
    assert terms["reg"].item() == 0.0
    assert abs(terms["patch"].item()) < 1e-6
    assert terms["cls"].item() < 1e-10
    terms["loss"].backward()
    assert finite_grad(traj) and float(traj.grad.abs().max()) < 1e-4


def test_accepts_the_batch_agent_axis_and_uses_the_target():
    fut = smooth_future(3, 12)
    out = model_output(fut, seed=1)
    agents = torch.stack([fut, fut + 100.0], dim=1)
    agent_mask = torch.stack([full_mask(3, 12), full_mask(3, 12)], dim=1)
    loss = TrajectoryLoss(dt=0.5)
    a = loss(out, fut, full_mask(3, 12))
    b = loss(out, agents, agent_mask)
    for name in a:
        torch.testing.assert_close(a[name], b[name])


def test_a_sample_without_future_changes_nothing():
    fut = smooth_future(3, 12)
    out = model_output(fut, seed=2)
    mask = full_mask(3, 12)
    mask[2] = False
    fut[2, 5] = float("nan")  # whatever an invalid step holds must not matter
    loss = TrajectoryLoss(dt=0.5, soft_temperature=1.0, scale=(10.0, 2.0))
    with_empty = loss(out, fut, mask)
    without = loss({k: v[:2] for k, v in out.items()}, fut[:2], mask[:2])
    for name in with_empty:
        torch.testing.assert_close(with_empty[name], without[name])


def test_constant_and_degenerate_trajectories_give_finite_losses_and_gradients():
    t = 12
    fut = torch.cat([torch.zeros(1, t, 2), torch.full((1, t, 2), 2.0), smooth_future(1, t)])
    traj = torch.zeros(3, 4, t, 2, requires_grad=True)  # an untrained model: every mode at rest
    out = {"traj": traj, "vel": torch.zeros(3, 4, t, 2, requires_grad=True),
           "logits": torch.zeros(3, 4, requires_grad=True)}
    terms = TrajectoryLoss(dt=0.5, scale=(10.0, 2.0))(out, fut, full_mask(3, t))
    assert all(torch.isfinite(v) for v in terms.values())
    terms["loss"].backward()
    assert all(finite_grad(out[key]) for key in out)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_total_on_cuda_equals_cpu():
    fut = smooth_future(4, 12)
    out = model_output(fut, seed=3)
    loss = TrajectoryLoss(dt=0.5, scale=(10.0, 2.0))
    want = loss(out, fut, full_mask(4, 12))
    got = loss.to("cuda")({k: v.detach().cuda() for k, v in out.items()}, fut.cuda(),
                          full_mask(4, 12).cuda())
    for name in want:
        torch.testing.assert_close(got[name].cpu(), want[name].detach(), rtol=1e-4, atol=1e-5)


def test_label_smoothing_matches_torch_cross_entropy():
    logits = torch.tensor([[0.3, -1.0, 2.0, 0.0], [1.0, 1.0, -2.0, 0.5]])
    best = torch.tensor([2, 0])
    got = classification_loss(logits, best, torch.tensor([True, True]), label_smoothing=0.1)
    want = torch.nn.functional.cross_entropy(logits, best, label_smoothing=0.1)
    assert math.isclose(float(got), float(want), rel_tol=1e-6)
    assert float(got) > float(classification_loss(logits, best, torch.tensor([True, True])))


def test_label_smoothing_keeps_the_scores_away_from_certainty():
    """Smoothed, the loss is minimal at p(best) = 1 - eps + eps / K, not at p(best) = 1."""
    eps, k = 0.2, 4
    p_best = 1 - eps + eps / k
    p = torch.full((1, k), (1 - p_best) / (k - 1))
    p[0, 1] = p_best
    logits = p.log().clone().requires_grad_()
    classification_loss(logits, torch.tensor([1]), torch.tensor([True]), label_smoothing=eps).backward()
    assert float(logits.grad.abs().max()) < 1e-6
    with pytest.raises(ValueError, match="label_smoothing"):
        TrajectoryLoss(label_smoothing=1.0)


# --- relaxed winner-takes-all ---------------------------------------------------------------


def test_relaxed_wta_weighs_the_winner_and_the_other_modes_mean():
    """reg = (1 - eps) L(winner) + eps mean_{k != winner} L(k), each L the mode's position and
    velocity term over the valid steps; the logged reg_pos / reg_vel stay the winner's."""
    fut = smooth_future(3, 12)
    mask = full_mask(3, 12)
    mask[1, 9:] = False
    g = torch.Generator().manual_seed(1)
    out = {"traj": fut[:, None] + torch.randn(3, 4, 12, 2, generator=g),
           "vel": torch.randn(3, 4, 12, 2, generator=g), "logits": torch.zeros(3, 4)}
    eps, dt = 0.1, 0.5
    got = TrajectoryLoss(wta_relax=eps, beta=0.0, gamma=0.0, dt=dt)(out, fut, mask)
    plain = TrajectoryLoss(beta=0.0, gamma=0.0, dt=dt)(out, fut, mask)
    best = best_mode(out["traj"], fut, mask)
    v_gt, v_mask = velocity_targets(fut, mask, dt)

    def mode_term(k: torch.Tensor) -> torch.Tensor:
        rows = torch.arange(3)
        return (regression_loss(out["traj"][rows, k], fut, mask)
                + regression_loss(out["vel"][rows, k], v_gt, v_mask))

    others = [mode_term(torch.tensor([k if k < int(b) else k + 1 for b in best])) for k in range(3)]
    want = (1 - eps) * mode_term(best) + eps * torch.stack(others).mean()
    torch.testing.assert_close(got["reg"], want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got["reg_pos"], plain["reg_pos"])
    torch.testing.assert_close(got["reg_vel"], plain["reg_vel"])


def test_relaxed_wta_trains_every_mode_and_eps_zero_is_plain_wta():
    fut = smooth_future(3, 12)
    base = fut[:, None] + torch.randn(3, 4, 12, 2, generator=torch.Generator().manual_seed(2))
    grads = {}
    for eps in (0.0, 0.05):
        traj = base.clone().requires_grad_()
        loss = TrajectoryLoss(alpha=1.0, beta=0.0, gamma=0.0, wta_relax=eps)
        loss({"traj": traj, "logits": torch.zeros(3, 4)}, fut, full_mask(3, 12))["loss"].backward()
        grads[eps] = traj.grad.abs().sum(dim=(2, 3))
    best = best_mode(base, fut, full_mask(3, 12))
    assert torch.equal(grads[0.0] > 0, torch.nn.functional.one_hot(best, 4).bool())
    assert bool((grads[0.05] > 0).all())
    with pytest.raises(ValueError, match="wta_relax"):
        TrajectoryLoss(wta_relax=1.0)


def test_evolving_wta_trains_the_closest_modes_then_the_winner():
    """k = ceil(K (1 - progress / f)) closest modes share L_reg (their mean term); from
    progress f on, and without a progress, it is plain winner-takes-all."""
    fut = smooth_future(3, 12)
    mask = full_mask(3, 12)
    base = fut[:, None] + torch.randn(3, 4, 12, 2, generator=torch.Generator().manual_seed(4))
    vel = torch.randn(3, 4, 12, 2, generator=torch.Generator().manual_seed(5))
    dt = 0.5
    loss = TrajectoryLoss(alpha=1.0, beta=0.0, gamma=0.0, ewta_fraction=0.5, dt=dt)
    assert [loss.winners(4, p) for p in (0.0, 0.1, 0.2, 0.3, 0.45, 0.5, 1.0)] == [4, 4, 3, 2, 1,
                                                                                  1, 1]
    disp = (base - fut[:, None]).norm(dim=-1).mean(-1)  # [B, K] mean displacement
    order = disp.argsort(dim=-1)
    v_gt, v_mask = velocity_targets(fut, mask, dt)

    def term(modes: torch.Tensor) -> torch.Tensor:  # modes [B] -> that mode's L_reg
        rows = torch.arange(3)
        return regression_loss(base[rows, modes], fut, mask) + regression_loss(
            vel[rows, modes], v_gt, v_mask)

    for progress, k in ((0.0, 4), (0.3, 2), (0.5, 1)):
        traj = base.clone().requires_grad_()
        got = loss({"traj": traj, "vel": vel, "logits": torch.zeros(3, 4)}, fut, mask,
                   progress)
        want = torch.stack([term(order[:, j]) for j in range(k)]).mean()
        torch.testing.assert_close(got["reg"], want, rtol=1e-5, atol=1e-6)
        got["loss"].backward()
        trained = traj.grad.abs().sum(dim=(2, 3)) > 0
        closest = torch.zeros(3, 4, dtype=torch.bool).scatter_(1, order[:, :k], True)
        assert torch.equal(trained, closest)
    plain = TrajectoryLoss(alpha=1.0, beta=0.0, gamma=0.0, dt=dt)
    out = {"traj": base, "vel": vel, "logits": torch.zeros(3, 4)}
    torch.testing.assert_close(loss(out, fut, mask)["reg"], plain(out, fut, mask)["reg"])
    with pytest.raises(ValueError, match="set one of them"):
        TrajectoryLoss(ewta_fraction=0.3, wta_relax=0.05)
    with pytest.raises(ValueError, match="ewta_fraction"):
        TrajectoryLoss(ewta_fraction=1.5)
