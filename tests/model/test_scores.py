"""mfp.model.scores: the recomputing autograd Functions of the score map are the composed ops,
in value and gradient (gradcheck in float64; masked -inf entries against autograd of the
composition), and they save less for backward."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mfp.model.scores import _MixScores, _PairGate, mix_scores, pair_gate


def _composed_mix(scores: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return weight * scores.softmax(-1) + (1 - weight) * torch.relu(scores).square()


def _composed_gate(u, v, weight, bias) -> torch.Tensor:
    return torch.sigmoid(F.linear(torch.relu(u.unsqueeze(2) + v.unsqueeze(1)), weight, bias))


@pytest.mark.parametrize("length", [5, 16])  # rows below 16 take the composed softmax
@pytest.mark.parametrize("weight_shape", ["gate", "scalar"])
def test_mix_has_the_composed_gradients(length: int, weight_shape: str) -> None:
    scores = torch.randn(1, 2, 3, length, dtype=torch.float64, requires_grad=True)
    shape = (1, 1, 3, length) if weight_shape == "gate" else ()
    weight = torch.rand(shape, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_MixScores.apply, (scores, weight))
    torch.testing.assert_close(_MixScores.apply(scores, weight), _composed_mix(scores, weight))


def test_mix_masked_entries_match_the_composition() -> None:
    scores = torch.randn(2, 3, 4, 6)
    scores[0, :, :, 4:] = float("-inf")  # masked keys, as the attention bias leaves them
    weight = torch.rand(2, 1, 4, 6)
    grads = []
    for fn in (mix_scores, _composed_mix):
        s, w = scores.clone().requires_grad_(), weight.clone().requires_grad_()
        out = fn(s, w)
        (out * torch.randn_like(out, generator=torch.Generator().manual_seed(1))).sum().backward()
        grads.append((out.detach(), s.grad, w.grad))
    for got, want in zip(*grads, strict=True):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    assert torch.equal(grads[0][1][0, :, :, 4:], torch.zeros(3, 4, 2))


def test_gate_has_the_composed_gradients() -> None:
    u = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    v = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(1, 3, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_PairGate.apply, (u, v, weight, bias))
    torch.testing.assert_close(pair_gate(u, v, weight, bias), _composed_gate(u, v, weight, bias))


def test_recomputing_functions_save_less_for_backward(saved_for_backward) -> None:
    u, v = torch.randn(8, 21, 16, requires_grad=True), torch.randn(8, 21, 16, requires_grad=True)
    weight, bias = torch.randn(1, 16, requires_grad=True), torch.randn(1, requires_grad=True)
    scores = torch.randn(8, 4, 21, 21, requires_grad=True)

    def composed():
        return _composed_mix(scores, _composed_gate(u, v, weight, bias).view(8, 1, 21, 21))

    def fused():
        return mix_scores(scores, pair_gate(u, v, weight, bias).view(8, 1, 21, 21))

    assert saved_for_backward(fused) < saved_for_backward(composed) / 3
    torch.testing.assert_close(fused(), composed(), atol=1e-6, rtol=1e-5)
