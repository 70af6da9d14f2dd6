"""Score-map maths of selective attention: a softmax for short rows, and the two
[B, h or 1, L_q, L_k]-sized parts as autograd Functions that save only their inputs and
recompute the rest in backward (training memory; the same function and the same gradients as
the composed ops, tested with gradcheck).

`mix_scores(S, w)`: A = w softmax(S) + (1 - w) ReLU(S)^2 over the masked scores
S [B, h, L_q, L_k] (masked entries -inf) and a weight w, the gate G [B, 1, L_q, L_k] or the
`weighted` mode's scalar w_1. Composed, autograd keeps softmax(S), ReLU(S), ReLU(S)^2 and a
copy of it for the in-place lerp (four tensors of the score map's size); here it keeps S,
softmax(S) and w.
Backward: dG = sum_h dA (DA - SA); dS = DA (dDA - sum_k dDA DA) + 2 ReLU(S) dSA with
dDA = w dA and dSA = (1 - w) dA.

`pair_gate(u, v, w_2, c_2)`: G = sigmoid(ReLU(u_a + v_b) w_2 + c_2) from the two halves of the
gate's first layer, u [B, L_q, H] and v [B, L_k, H] -> [B, L_q, L_k, 1]. Composed, autograd
keeps the [B, L_q, L_k, H] hidden tensor (the largest one of the layer); here it keeps u, v and
G and recomputes the hidden tensor in backward.

Both run only where autograd records in eager mode (`recompute_active`); inference, tracing,
compiling and exporting use the composed ops.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def recompute_active() -> bool:
    return (torch.is_grad_enabled() and not torch.jit.is_tracing() and not torch.jit.is_scripting()
            and not torch.compiler.is_compiling() and not torch.compiler.is_exporting())


# PyTorch's CPU softmax kernel takes a scalar path when the reduced axis is shorter than one
# vector register (16 fp32 lanes with AVX-512): measured ~10x slower than exp / sum / div at
# L_k = 11 (the trend branch), e.g. 5.2 ms vs 0.75 ms on [544, 4, 11, 11]; at L_k >= 16 the
# kernel is the faster one. Same function either way (within float rounding, ~2e-7).
_SHORT_SOFTMAX = 16


def softmax_lastdim(x: Tensor) -> Tensor:
    """softmax(x, dim=-1), composed by hand for short CPU rows (see `_SHORT_SOFTMAX`)."""
    length = x.shape[-1]
    # compilers and exporters keep the one softmax op (and no guard on a symbolic length)
    if (not isinstance(length, int) or length >= _SHORT_SOFTMAX or x.device.type != "cpu"
            or torch.compiler.is_compiling() or torch.compiler.is_exporting()):
        return x.softmax(dim=-1)
    e = x - x.amax(dim=-1, keepdim=True)
    if torch.is_grad_enabled() and x.requires_grad:  # exp keeps its output for autograd
        e = e.exp()
        return e / e.sum(dim=-1, keepdim=True)
    e = e.exp_()
    return e.div_(e.sum(dim=-1, keepdim=True))


class _MixScores(torch.autograd.Function):
    @staticmethod
    def forward(ctx, scores: Tensor, weight: Tensor) -> Tensor:
        dense = softmax_lastdim(scores)
        ctx.save_for_backward(scores, dense, weight)
        return torch.relu(scores).square_().lerp_(dense, weight)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, Tensor | None]:
        scores, dense, weight = ctx.saved_tensors
        relu = torch.relu(scores)  # recomputed; the sparse branch is relu^2
        grad_weight = None
        if ctx.needs_input_grad[1]:
            per_entry = grad * (dense - relu.square())
            grad_weight = (per_entry.sum() if weight.dim() == 0
                           else per_entry.sum_to_size(weight.shape))
        grad_dense = grad * weight
        grad_sparse = grad - grad_dense
        grad_scores = torch._softmax_backward_data(grad_dense, dense, -1, dense.dtype)
        return grad_scores.add_(relu.mul_(grad_sparse).mul_(2.0)), grad_weight


class _PairGate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u: Tensor, v: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        hidden = (u.unsqueeze(2) + v.unsqueeze(1)).relu_()
        gate = F.linear(hidden, weight, bias).sigmoid_()  # [B, L_q, L_k, 1]
        ctx.save_for_backward(u, v, weight, gate)
        return gate

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        u, v, weight, gate = ctx.saved_tensors
        hidden = (u.unsqueeze(2) + v.unsqueeze(1)).relu_()  # recomputed [B, L_q, L_k, H]
        logit = grad * gate * (1.0 - gate)  # d/d(pre-sigmoid) [B, L_q, L_k, 1]
        h = hidden.shape[-1]
        grad_weight = (logit.reshape(1, -1) @ hidden.reshape(-1, h)).view_as(weight)
        grad_bias = logit.sum().view(weight.shape[0])
        # d hidden = logit w_h where unit h is active (ReLU'); w_h is the same for every pair, so
        # it scales the sums instead of the [B, L_q, L_k, H] tensor, which is reused in place
        active = hidden.gt_(0.0).mul_(logit)  # [B, L_q, L_k, H]: logit where the unit is on
        w = weight.view(h)
        return active.sum(2) * w, active.sum(1) * w, grad_weight, grad_bias


def mix_scores(scores: Tensor, weight: Tensor) -> Tensor:
    """w softmax(S) + (1 - w) ReLU(S)^2: scores [B, h, L_q, L_k], weight broadcastable."""
    if recompute_active():
        return _MixScores.apply(scores, weight)
    attn = torch.relu(scores)  # ReLU keeps its output for autograd
    attn = attn.square() if torch.is_grad_enabled() else attn.square_()
    return attn.lerp_(softmax_lastdim(scores), weight)


def pair_gate(u: Tensor, v: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """sigmoid(ReLU(u_a + v_b) w^T + c): u [B, L_q, H], v [B, L_k, H] -> [B, L_q, L_k, 1]."""
    if recompute_active():
        return _PairGate.apply(u, v, weight, bias)
    # in place: the [B, L_q, L_k, H] tensor is the gate's only L^2 cost, allocate it once
    hidden = (u.unsqueeze(2) + v.unsqueeze(1)).relu_()
    # F.linear, not the fused oneDNN call: with one output column that primitive is slower
    return F.linear(hidden, weight, bias).sigmoid_()
