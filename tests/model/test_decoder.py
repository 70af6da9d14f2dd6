import pytest
import torch

from mfp.model.decoder import MultimodalHead


@pytest.mark.parametrize(("k", "t_f"), [(1, 30), (6, 30), (5, 12), (10, 12)])
def test_head_shapes(k: int, t_f: int) -> None:
    head = MultimodalHead(16, t_f)
    out = head(torch.randn(3, k, 16))
    assert out["traj"].shape == (3, k, t_f, 2)
    assert out["vel"].shape == (3, k, t_f, 2)
    assert out["logits"].shape == (3, k)


def test_modes_are_decoded_independently() -> None:
    head = MultimodalHead(16, 12)
    modes = torch.randn(2, 5, 16)
    changed = modes.clone()
    changed[:, 2] += 1.0
    a, b = head(modes), head(changed)
    for key in ("traj", "vel", "logits"):
        moved = (a[key] - b[key]).abs().flatten(2).amax(-1) if a[key].dim() > 2 \
            else (a[key] - b[key]).abs()
        assert (moved[:, 2] > 0).all()
        assert torch.equal(moved[:, [0, 1, 3, 4]], torch.zeros(2, 4))


def test_packed_head_equals_the_three_mlps() -> None:
    """One GEMM for the three first layers, each second layer on its slice of its output: each
    MLP's own output, in inference and in training (gradients per MLP)."""
    head = MultimodalHead(16, 12)
    modes = torch.randn(2, 5, 16)
    with torch.inference_mode():
        out = head(modes)
    with torch.no_grad():
        torch.testing.assert_close(out["traj"], head.traj(modes).view(2, 5, 12, 2))
        torch.testing.assert_close(out["vel"], head.vel(modes).view(2, 5, 12, 2))
        torch.testing.assert_close(out["logits"], head.score(modes).squeeze(-1))
    out = head(modes)
    (out["traj"].square().sum() + out["vel"].sum() + out["logits"].exp().sum()).backward()
    packed = [p.grad.clone() for p in head.parameters()]
    head.zero_grad()
    (head.traj(modes).square().sum() + head.vel(modes).sum()
     + head.score(modes).exp().sum()).backward()
    for got, want in zip(packed, (p.grad for p in head.parameters()), strict=True):
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
