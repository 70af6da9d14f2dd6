"""Training losses of the paper's decoder section: L_total = alpha L_reg + beta L_cls + gamma L_patch.

- **L_reg** (point level, as in HiVT / MTR, which the paper cites): winner-takes-all over the K
  modes. The best mode is the one with the smallest mean displacement over the valid future
  steps, chosen without gradient (ties: the lower mode index). On that mode: smooth-L1 or Laplace
  NLL on the positions, plus the same on the velocities when the model outputs `vel`. Ground-truth
  velocities are finite differences of `fut` divided by `dt`; the first one starts from the
  frame origin, which is the target's current position in the target-centric frame. With
  `wta_relax` = eps (not in the paper; off by default) the winner's term weighs `1 - eps` and
  the mean of the other modes' terms `eps` (relaxed winner-takes-all, Rupprecht et al., ICCV
  2017): under plain WTA a mode learns only from the scenes it wins, so a mode that wins few
  keeps whatever it learnt early (on small real data often a fixed offset, the same in every
  scene); the relaxed term gives every mode a small gradient from every scene. With
  `ewta_fraction` = f (not in the paper; off by default; not with `wta_relax`) the term is
  evolving winner-takes-all (Makansi et al., CVPR 2019): the mean term of the k modes closest
  to the ground truth, k falling from K at the start of training to 1 (plain WTA) once a
  fraction f of the optimizer steps is done, `k = ceil(K (1 - progress / f))`; every mode
  trains on every scene at first, and the modes specialise as k falls. The trainer passes
  `progress`; evaluation and any call without it use k = 1.
- **L_cls**: cross-entropy of the mode logits against the best mode, or, with
  `soft_temperature`, against `softmax(-displacement / temperature)` over the modes. With
  `label_smoothing` = eps (not in the paper; off by default) the target is mixed with the uniform
  distribution, `(1 - eps) q + eps / K`, as `torch.nn.functional.cross_entropy` does, so the
  most probable mode's score is not pushed to certainty on scenes where several modes are close.
- **L_patch** (`shared/method.md` section 2, PS loss): on the best mode, both trajectories are
  divided by a fixed per-axis `scale` and cut into patches along time; per patch and axis,
  `L_corr = 1 - Pearson`, `L_var = KL(softmax(gt patch) || softmax(pred patch))` (softmax is
  shift-invariant, so this is the paper's softmax of mean-removed patches) and
  `L_mean = |mean gt - mean pred|`, each averaged over the valid patches; `L_patch` is their sum.

Choices the paper leaves open, and how we resolved them:

- L_patch is the plain sum of the three terms, as in the paper's equation; the PS-loss
  reference's gradient-norm weighting (GDW) needs the model's last layer and is not part of the
  paper's loss. `corr_weight` / `var_weight` / `mean_weight` allow fixed re-weighting.
- Patch length: a fixed `patch_len`, or `None` for the reference's Fourier-adaptive choice
  (`p = min((T_f // f*) // 2, patch_len_max)`, f* the dominant non-DC frequency of the
  ground truth in the batch). Stride defaults to `p // 2`. Guards: `2 <= p <= T_f`, `s >= 1`; for
  T_f = 12 this gives p = 6, s = 3, three patches. A horizon shorter than two steps has no patch
  and the term is 0. `cover_tail` adds one patch aligned to the last step when the stride leaves
  a remainder (T_f = 30, p = 15, s = 7).
- Missing future steps: a patch counts only if all of its steps are valid; samples without a
  valid step are left out of every term (and a batch with none gives exactly 0).
- Epsilons: `sigma = sqrt(var + sigma_eps)` keeps the gradient of the standard deviation finite
  at zero variance (a bare sqrt gives inf * 0 = NaN); `corr_eps` (the reference's 1e-5) on both
  sides of the Pearson ratio makes a constant patch count as perfectly correlated. With the
  default `sigma_eps = 1e-12` an exact hit costs at most `1e-12 / (var + 1e-5)` per patch (below
  1e-6), and its gradient is ~0. The patch loss is computed in float32 whatever the autocast dtype
  so `sigma_eps` cannot underflow.
- Regression reduction: per-step loss summed over x and y, averaged over all valid steps of the
  batch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

REG_TYPES = ("smooth_l1", "laplace")


def target_future(fut: torch.Tensor, fut_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The target's future `[B, T_f, 2]` and mask `[B, T_f]` from either those shapes or the
    batch's `[B, A, T_f, 2]` / `[B, A, T_f]` (target at agent index 0)."""
    if fut.ndim == 4:
        fut = fut[:, 0]
    if fut_mask.ndim == 3:
        fut_mask = fut_mask[:, 0]
    if fut.ndim != 3 or fut.shape[-1] != 2 or tuple(fut_mask.shape) != tuple(fut.shape[:2]):
        raise ValueError(f"expected fut [B, T_f, 2] and fut_mask [B, T_f] (or with an agent axis), "
                         f"got {tuple(fut.shape)} and {tuple(fut_mask.shape)}")
    return fut, fut_mask.to(torch.bool)


@torch.no_grad()
def mode_displacement(traj: torch.Tensor, fut: torch.Tensor, fut_mask: torch.Tensor) -> torch.Tensor:
    """Mean displacement of every mode over the valid steps, `[B, K]` (0 with no valid step)."""
    dist = torch.linalg.vector_norm(traj.detach() - fut[:, None], dim=-1)  # [B, K, T]
    m = fut_mask[:, None].to(dist.dtype)
    return (dist * m).sum(-1) / m.sum(-1).clamp_min(1.0)


def best_mode(traj: torch.Tensor, fut: torch.Tensor, fut_mask: torch.Tensor) -> torch.Tensor:
    """Winner-takes-all index `[B]`: smallest mean displacement, the lower index on ties."""
    return mode_displacement(traj, fut, fut_mask).argmin(-1)


def _gather_mode(x: torch.Tensor, best: torch.Tensor) -> torch.Tensor:
    """`x[b, best[b]]` for `x` [B, K, ...]."""
    return x[torch.arange(x.shape[0], device=x.device), best]


def velocity_targets(
    fut: torch.Tensor, fut_mask: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Finite-difference velocities `[B, T_f, 2]` and their validity `[B, T_f]`.

    Step t uses `fut[t] - fut[t-1]`, with `fut[-1]` the origin (the target's current position in
    the target-centric frame); it is valid when both positions are.
    """
    if dt is None or dt <= 0:
        raise ValueError(f"dt must be the positive future step in seconds (0.5 for nuScenes, "
                         f"0.1 for Argoverse), got {dt!r}")
    prev = torch.cat([torch.zeros_like(fut[:, :1]), fut[:, :-1]], dim=1)
    prev_ok = torch.cat([torch.ones_like(fut_mask[:, :1]), fut_mask[:, :-1]], dim=1)
    return (fut - prev) / dt, fut_mask & prev_ok


def regression_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor,
    reg_type: str = "smooth_l1",
    scale: torch.Tensor | None = None,
    smooth_l1_beta: float = 1.0,
    laplace_eps: float = 1e-6,
) -> torch.Tensor:
    """Point-level loss of one mode per sample: `pred`, `gt` [B, T, 2], `mask` [B, T].

    `reg_type="laplace"` needs `scale` [B, T, 2] (the Laplace b, clamped at `laplace_eps`) and
    gives the NLL `log(2b) + |gt - pred| / b`. Summed over x, y; mean over valid steps.
    """
    if reg_type == "smooth_l1":
        per = F.smooth_l1_loss(pred, gt, reduction="none", beta=smooth_l1_beta)
    elif reg_type == "laplace":
        if scale is None:
            raise ValueError("reg_type='laplace' needs the Laplace scale: the model output must "
                             "carry 'scale' (and 'vel_scale' when it outputs 'vel'), [B, K, T_f, 2]")
        b = scale.clamp_min(laplace_eps)
        per = torch.log(2 * b) + (gt - pred).abs() / b
    else:
        raise ValueError(f"reg_type must be one of {REG_TYPES}, got {reg_type!r}")
    m = mask.to(per.dtype)
    return (per.sum(-1) * m).sum() / m.sum().clamp_min(1.0)


def classification_loss(
    logits: torch.Tensor,
    best: torch.Tensor,
    sample_mask: torch.Tensor,
    displacement: torch.Tensor | None = None,
    soft_temperature: float | None = None,
    label_smoothing: float = 0.0,
) -> torch.Tensor:
    """Cross-entropy of `logits` [B, K] against the best mode `best` [B], over samples in
    `sample_mask` [B]; with `soft_temperature`, the target is `softmax(-displacement / T)`;
    `label_smoothing` eps mixes the target with the uniform one, `(1 - eps) q + eps / K`."""
    if not 0.0 <= label_smoothing < 1.0:
        raise ValueError(f"label_smoothing must be in [0, 1), got {label_smoothing!r}")
    logp = F.log_softmax(logits.float(), dim=-1)
    if soft_temperature is None:
        per = -logp.gather(1, best[:, None]).squeeze(1)
    else:
        if displacement is None or soft_temperature <= 0:
            raise ValueError("soft targets need the mode displacements and a positive temperature")
        q = torch.softmax(-displacement.detach().float() / soft_temperature, dim=-1)
        per = -(q * logp).sum(-1)
    if label_smoothing:
        per = (1.0 - label_smoothing) * per - label_smoothing * logp.mean(-1)
    m = sample_mask.to(per.dtype)
    return (per * m).sum() / m.sum().clamp_min(1.0)


def patch_size(
    t_f: int,
    patch_len: int | None = None,
    patch_stride: int | None = None,
    gt: torch.Tensor | None = None,
    gt_mask: torch.Tensor | None = None,
    patch_len_max: int = 24,
) -> tuple[int, int]:
    """Patch length and stride for a horizon of `t_f` steps, guarded to `2 <= p <= t_f`, `s >= 1`.

    `patch_len=None` picks the reference's Fourier-adaptive length from `gt` [B, T_f, 2]: the
    dominant non-DC frequency f* of the amplitude spectrum averaged over the samples with complete
    futures and both axes, `p = min((t_f // f*) // 2, patch_len_max)`; f* = 1 when no sample is
    complete. Call only with `t_f >= 2`.
    """
    if patch_len is None:
        f_star = 1
        if gt is not None and t_f >= 3:
            full = gt_mask.all(-1) if gt_mask is not None else torch.ones(
                gt.shape[0], dtype=torch.bool, device=gt.device)
            if bool(full.any()):
                amp = torch.fft.rfft(gt[full].detach().float(), dim=1).abs().mean(dim=(0, 2))
                amp[0] = 0
                f_star = max(int(amp.argmax()), 1)
        patch_len = min((t_f // f_star) // 2, patch_len_max)
    p = min(max(int(patch_len), 2), t_f)
    s = max(int(patch_stride) if patch_stride is not None else p // 2, 1)
    return p, s


def _patchify(x: torch.Tensor, p: int, s: int, cover_tail: bool) -> torch.Tensor:
    """[B, T, ...] -> [B, Np, ..., p] along time, optionally with a patch ending at the last step."""
    patches = x.unfold(1, p, s)
    t = x.shape[1]
    if cover_tail and (t - p) % s != 0:
        patches = torch.cat([patches, x[:, t - p:].movedim(1, -1).unsqueeze(1)], dim=1)
    return patches


def patch_structural_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor,
    scale: torch.Tensor | Sequence[float] | float = 1.0,
    patch_len: int | None = None,
    patch_stride: int | None = None,
    patch_len_max: int = 24,
    cover_tail: bool = False,
    corr_eps: float = 1e-5,
    sigma_eps: float = 1e-12,
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> dict[str, torch.Tensor]:
    """The PS loss of one mode per sample: `pred`, `gt` [B, T_f, 2], `mask` [B, T_f].

    Returns `patch` (weighted sum) and its parts `patch_corr`, `patch_var`, `patch_mean`, each a
    0-d float32 tensor (see the module docstring for the definition and the guards).
    """
    pred32, gt32 = pred.float(), gt.float()
    scale_t = torch.as_tensor(scale, dtype=torch.float32, device=pred.device)
    x, y = pred32 / scale_t, gt32 / scale_t
    t_f = x.shape[1]
    zero = x.sum() * 0.0  # keeps the graph connected when nothing counts
    if t_f < 2:
        return {"patch": zero, "patch_corr": zero, "patch_var": zero, "patch_mean": zero}
    p, s = patch_size(t_f, patch_len, patch_stride, y, mask, patch_len_max)
    xp = _patchify(x, p, s, cover_tail)  # [B, Np, 2, p]
    yp = _patchify(y, p, s, cover_tail)
    ok = _patchify(mask.to(torch.bool), p, s, cover_tail).all(-1)  # [B, Np]
    w = ok[..., None].expand(-1, -1, xp.shape[2]).to(torch.float32)  # [B, Np, 2]
    n = w.sum().clamp_min(1.0)  # no valid patch: every weight is 0 and each term is exactly 0

    mu_x, mu_y = xp.mean(-1), yp.mean(-1)
    dx, dy = xp - mu_x[..., None], yp - mu_y[..., None]
    var_x, var_y = (dx * dx).mean(-1), (dy * dy).mean(-1)
    cov = (dx * dy).mean(-1)
    sigma_x, sigma_y = torch.sqrt(var_x + sigma_eps), torch.sqrt(var_y + sigma_eps)
    rho = (cov + corr_eps) / (sigma_x * sigma_y + corr_eps)
    corr = 1.0 - rho

    log_q = F.log_softmax(xp, dim=-1)
    log_p = F.log_softmax(yp, dim=-1)
    var = (log_p.exp() * (log_p - log_q)).sum(-1)

    mean = (mu_y - mu_x).abs()

    def avg(v: torch.Tensor) -> torch.Tensor:
        return (v * w).sum() / n

    parts = {"patch_corr": avg(corr), "patch_var": avg(var), "patch_mean": avg(mean)}
    total = weights[0] * parts["patch_corr"] + weights[1] * parts["patch_var"] + \
        weights[2] * parts["patch_mean"]
    return {"patch": total, **parts}


class TrajectoryLoss(nn.Module):
    """alpha * L_reg + beta * L_cls + gamma * L_patch from the model output and the target future.

    `forward(output, fut, fut_mask)`: `output` holds `traj` [B, K, T_f, 2], `logits` [B, K] and
    optionally `vel` [B, K, T_f, 2] (and `scale` / `vel_scale` for the Laplace NLL); `fut`,
    `fut_mask` are the target's future ([B, T_f, 2] / [B, T_f], or the batch's agent-major
    tensors, of which agent 0 is used). Returns a dict of 0-d tensors: `loss` (the total), `reg`,
    `cls`, `patch` and the parts `reg_pos`, `reg_vel`, `patch_corr`, `patch_var`, `patch_mean`.
    A term whose weight is 0 (gamma = 0 is the paper's "w/o patch loss" row) is still reported,
    computed without gradient, and is not part of `loss`.
    """

    def __init__(
        self,
        alpha: float = 1.0,
        beta: float = 1.0,
        gamma: float = 1.0,
        reg_type: str = "smooth_l1",
        smooth_l1_beta: float = 1.0,
        laplace_eps: float = 1e-6,
        vel_weight: float = 1.0,
        wta_relax: float = 0.0,
        ewta_fraction: float = 0.0,
        dt: float | None = None,
        soft_temperature: float | None = None,
        label_smoothing: float = 0.0,
        patch_len: int | None = None,
        patch_stride: int | None = None,
        patch_len_max: int = 24,
        cover_tail: bool = False,
        scale: Sequence[float] | float = (1.0, 1.0),
        corr_weight: float = 1.0,
        var_weight: float = 1.0,
        mean_weight: float = 1.0,
        corr_eps: float = 1e-5,
        sigma_eps: float = 1e-12,
    ) -> None:
        super().__init__()
        if reg_type not in REG_TYPES:
            raise ValueError(f"reg_type must be one of {REG_TYPES}, got {reg_type!r}")
        if dt is not None and dt <= 0:
            raise ValueError(f"dt must be positive seconds per future step, got {dt!r}")
        self.alpha, self.beta, self.gamma = float(alpha), float(beta), float(gamma)
        self.reg_type, self.smooth_l1_beta, self.laplace_eps = reg_type, smooth_l1_beta, laplace_eps
        self.vel_weight, self.dt, self.soft_temperature = float(vel_weight), dt, soft_temperature
        if not 0.0 <= float(label_smoothing) < 1.0:
            raise ValueError(f"model.loss.label_smoothing must be in [0, 1), got {label_smoothing!r}")
        self.label_smoothing = float(label_smoothing)
        if not 0.0 <= float(wta_relax) < 1.0:
            raise ValueError(f"model.loss.wta_relax must be in [0, 1), got {wta_relax!r}")
        self.wta_relax = float(wta_relax)
        if not 0.0 <= float(ewta_fraction) <= 1.0:
            raise ValueError(f"model.loss.ewta_fraction must be in [0, 1], got {ewta_fraction!r}")
        if ewta_fraction and wta_relax:
            raise ValueError("model.loss.ewta_fraction and model.loss.wta_relax are two ways to "
                             "train more than the winning mode; set one of them (the other 0)")
        self.ewta_fraction = float(ewta_fraction)
        self.patch_kwargs = dict(
            patch_len=patch_len, patch_stride=patch_stride, patch_len_max=patch_len_max,
            cover_tail=cover_tail, corr_eps=corr_eps, sigma_eps=sigma_eps,
            weights=(float(corr_weight), float(var_weight), float(mean_weight)),
        )
        scale_t = torch.as_tensor(scale, dtype=torch.float32).reshape(-1)
        if scale_t.numel() not in (1, 2) or not bool((scale_t > 0).all()):
            raise ValueError(f"scale must be one or two positive numbers (per-axis std of the "
                             f"future coordinates), got {scale!r}")
        self.register_buffer("scale", scale_t.expand(2).clone(), persistent=False)

    def winners(self, num_modes: int, progress: float = 1.0) -> int:
        """How many of the closest modes L_reg trains at `progress` (the fraction of training
        done): 1, or with `ewta_fraction` f, `ceil(K (1 - progress / f))` until progress f."""
        if self.ewta_fraction == 0 or progress >= self.ewta_fraction:
            return 1
        return max(1, min(num_modes, math.ceil(num_modes * (1 - progress / self.ewta_fraction))))

    def _reg(self, output: Mapping[str, torch.Tensor], fut, fut_mask, best, disp,
             progress: float) -> dict[str, torch.Tensor]:
        """L_reg on the winner (`reg_pos`, `reg_vel` its parts); with `wta_relax` eps, `reg` is
        `(1 - eps)` times the winner's term plus `eps` times the other modes' mean term; with
        `ewta_fraction`, the mean term of the `winners(K, progress)` closest modes."""
        k = self.winners(disp.shape[-1], progress)
        if k > 1:  # evolving WTA: the k closest modes (normalised per valid step, so their mean)
            closest = disp.topk(k, dim=-1, largest=False).indices  # [B, k]
            rows = torch.arange(disp.shape[0], device=disp.device)[:, None]
            return self._mode_reg(output, fut[:, None].expand(-1, k, -1, -1).flatten(0, 1),
                                  fut_mask[:, None].expand(-1, k, -1).flatten(0, 1),
                                  lambda x: x[rows, closest].flatten(0, 1))
        winner = self._mode_reg(output, fut, fut_mask, lambda x: _gather_mode(x, best))
        if self.wta_relax == 0:
            return winner
        k = output["traj"].shape[1]
        if k < 2:
            return winner
        # every mode's term, normalised like the winner's (per valid step of the batch), so the
        # others' mean is (K * every - winner) / (K - 1)
        every = self._mode_reg(output, fut[:, None].expand(-1, k, -1, -1).flatten(0, 1),
                               fut_mask[:, None].expand(-1, k, -1).flatten(0, 1),
                               lambda x: x.flatten(0, 1))
        others = (k * every["reg"] - winner["reg"]) / (k - 1)
        return {**winner, "reg": (1.0 - self.wta_relax) * winner["reg"] + self.wta_relax * others}

    def _mode_reg(self, output: Mapping[str, torch.Tensor], fut, fut_mask, pick) -> dict[str, torch.Tensor]:
        """Positions (+ velocities) term of the modes `pick` selects from `[B, K, ...]` outputs,
        against `fut` [N, T_f, 2] / `fut_mask` [N, T_f] (N rows of the picked modes)."""
        laplace = self.reg_type == "laplace"
        traj = pick(output["traj"]).float()
        pos_scale = pick(output["scale"]).float() if laplace and "scale" in output else None
        kw = dict(reg_type=self.reg_type, smooth_l1_beta=self.smooth_l1_beta,
                  laplace_eps=self.laplace_eps)
        pos = regression_loss(traj, fut, fut_mask, scale=pos_scale, **kw)
        vel = output.get("vel")
        if vel is None or self.vel_weight == 0:
            return {"reg": pos, "reg_pos": pos, "reg_vel": torch.zeros_like(pos)}
        if self.dt is None:
            raise ValueError("the model outputs 'vel', so TrajectoryLoss needs dt (seconds per "
                             "future step: 0.5 for nuScenes, 0.1 for Argoverse)")
        v_gt, v_mask = velocity_targets(fut, fut_mask, self.dt)
        v_scale = (pick(output["vel_scale"]).float()
                   if laplace and "vel_scale" in output else None)
        v = regression_loss(pick(vel).float(), v_gt, v_mask, scale=v_scale, **kw)
        return {"reg": pos + self.vel_weight * v, "reg_pos": pos, "reg_vel": v}

    def forward(
        self, output: Mapping[str, torch.Tensor], fut: torch.Tensor, fut_mask: torch.Tensor,
        progress: float = 1.0,
    ) -> dict[str, torch.Tensor]:
        """`progress`: the fraction of training done (only `ewta_fraction` reads it)."""
        fut, fut_mask = target_future(fut, fut_mask)
        # Invalid steps are zero by the batch contract; enforce it so a NaN there cannot leak
        # through the masked sums (0 * NaN = NaN).
        fut = torch.where(fut_mask[..., None], fut.float(), 0.0)
        traj = output["traj"]
        if traj.ndim != 4 or (traj.shape[0], *traj.shape[2:]) != tuple(fut.shape):
            raise ValueError(f"output['traj'] must be [B, K, T_f, 2] matching fut {tuple(fut.shape)}, "
                             f"got {tuple(traj.shape)}")
        disp = mode_displacement(traj.float(), fut, fut_mask)
        best = disp.argmin(-1)
        has_future = fut_mask.any(-1)

        def term(weight: float, fn):
            if weight == 0:
                with torch.no_grad():
                    return fn()
            return fn()

        out: dict[str, torch.Tensor] = {}
        out.update(term(self.alpha, lambda: self._reg(output, fut, fut_mask, best, disp,
                                                       progress)))
        out["cls"] = term(self.beta, lambda: classification_loss(
            output["logits"], best, has_future, disp, self.soft_temperature,
            self.label_smoothing))
        out.update(term(self.gamma, lambda: patch_structural_loss(
            _gather_mode(traj, best), fut, fut_mask, self.scale, **self.patch_kwargs)))
        total = torch.zeros((), dtype=torch.float32, device=fut.device)
        for weight, name in ((self.alpha, "reg"), (self.beta, "cls"), (self.gamma, "patch")):
            if weight != 0:
                total = total + weight * out[name]
        out["loss"] = total
        return out
