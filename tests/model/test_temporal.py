import pytest
import torch

from mfp.model.attention import ATTENTION_MODES
from mfp.model.temporal import TemporalBranch, TemporalEncoder

D = 16


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_branch_is_causal_and_summary_sees_every_step(mode: str) -> None:
    branch = TemporalBranch(D, 10, heads=2, layers=2, mode=mode, gate_hidden=8).eval()
    tokens = torch.randn(2, 10, D)
    valid = torch.ones(2, 10, dtype=torch.bool)
    t = 6
    changed = tokens.clone()
    changed[:, t] += torch.randn(2, D)  # not a constant shift: LayerNorm removes those
    before, after = branch.encode(tokens, valid), branch.encode(changed, valid)
    assert before.shape == (2, 11, D)
    torch.testing.assert_close(before[:, :t], after[:, :t], atol=1e-6, rtol=0)
    assert (before[:, t] - after[:, t]).abs().amax() > 1e-4
    if mode != "sparse":  # ReLU^2 may legitimately give step t zero weight
        assert (before[:, -1] - after[:, -1]).abs().amax(-1).min() > 1e-4
    torch.testing.assert_close(branch(tokens, valid), before[:, -1])


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_branch_ignores_masked_steps(mode: str) -> None:
    branch = TemporalBranch(D, 8, heads=2, layers=2, mode=mode, gate_hidden=8).eval()
    tokens = torch.randn(3, 8, D)
    valid = torch.ones(3, 8, dtype=torch.bool)
    valid[0, :3] = False
    valid[1, 5] = False
    valid[2] = False  # a padded agent: only the summary token is valid
    noisy = torch.where(valid[..., None], tokens, torch.randn_like(tokens) * 30)
    out = branch(tokens, valid)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, branch(noisy, valid))


@pytest.mark.parametrize(("t_h", "patch", "stride"), [(20, 4, 2), (5, 2, 1)])
def test_encoder_gives_one_node_per_agent(t_h: int, patch: int, stride: int) -> None:
    enc = TemporalEncoder(D, t_h, heads=2, layers=2, patch_len=patch, patch_stride=stride)
    e = torch.randn(7, t_h, D)
    valid = torch.ones(7, t_h, dtype=torch.bool)
    assert enc(e, valid).shape == (7, D)


def test_trend_switch_drops_the_trend_branch() -> None:
    full = TemporalEncoder(D, 20, heads=2, layers=2).eval()
    points_only = TemporalEncoder(D, 20, heads=2, layers=2, trend=False).eval()
    assert points_only.patcher is None and points_only.trends is None
    assert _count(points_only) < _count(full)
    # the trend branch carries information the point branch alone does not
    e = torch.randn(4, 20, D)
    valid = torch.ones(4, 20, dtype=torch.bool)
    z_point = full.points(e, valid)
    patches, patch_valid = full.patcher(e, valid)
    z_trend = full.trends(patches, patch_valid)
    torch.testing.assert_close(full(e, valid), full.fuse(torch.cat([z_point, z_trend], -1)))
    assert points_only(e, valid).shape == (4, D)
