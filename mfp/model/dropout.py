"""Dropout whose Bernoulli mask costs a quarter of a random draw per element on CPU.

`dropout(x, p, training)` has the distribution of `F.dropout`: each element is zeroed with
probability p and the others scaled by 1 / (1 - p), independently. PyTorch's CPU dropout draws
one random number per element (`bernoulli_`), ~8-10 ns an element on the 2-core AMD EPYC
measured: in a training step at batch 64 its 32 calls (four per attention block: the attention
map, the FFN's 4D-wide hidden tensor and both residual branches) take about a quarter of the
step. Here each 64-bit draw of the same generator (`random_` on int64, 63 random bits) is cut
into four 15-bit uniforms, and an element is dropped when its uniform falls below
round(p * 2^15): the drop probability is p rounded to a multiple of 2^-15 (0.1 -> 0.100006).
The draws come from torch's default generator, so seeding (`seed_everything`) and activation
checkpointing (which saves and restores the generator state) replay the same masks.

Autograd keeps the boolean mask (one byte per element; `F.dropout` on CPU keeps a float one)
and the backward pass is the same masked scaling of the gradient. Off CPU, or while tracing,
compiling or exporting, `F.dropout` runs (those paths fuse or own their random numbers).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_BITS = 15  # bits per uniform: four of them in each 63-bit draw
_LEVELS = 1 << _BITS


def keep_mask(shape: torch.Size | tuple[int, ...], p: float, device: torch.device) -> Tensor:
    """[*shape] bool, True where an element is kept (dropped with probability
    round(p * 2^15) / 2^15)."""
    n = math.prod(shape)
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_()
    uniforms = words.view(torch.int16)[:n]  # four 16-bit slices per word, the top bit of
    # the highest slice always 0: keep 15 bits of each
    return uniforms.bitwise_and_(_LEVELS - 1).ge(round(p * _LEVELS)).view(shape)


def _factor(keep: Tensor, scale: float, dtype: torch.dtype) -> Tensor:
    """The mask as a float factor, 0 or `scale`: a product of two float tensors is one pass, a
    product with a boolean tensor (or `masked_fill`) converts or branches per element."""
    return keep.to(dtype).mul_(scale)


class _Dropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, p: float) -> Tensor:
        keep = keep_mask(x.shape, p, x.device)
        ctx.save_for_backward(keep)  # one byte per element; the factor is rebuilt in backward
        ctx.scale = 1.0 / (1.0 - p)
        return x * _factor(keep, ctx.scale, x.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        (keep,) = ctx.saved_tensors
        return grad * _factor(keep, ctx.scale, grad.dtype), None


def _fast_path(x: Tensor) -> bool:
    return (x.device.type == "cpu" and x.is_floating_point() and not torch.jit.is_tracing()
            and not torch.jit.is_scripting() and not torch.compiler.is_compiling()
            and not torch.compiler.is_exporting())


def dropout(x: Tensor, p: float, training: bool = True) -> Tensor:
    """`F.dropout(x, p, training)` in distribution (see the module docstring)."""
    if not training or p == 0.0:
        return x
    if p == 1.0 or not _fast_path(x):
        return F.dropout(x, p, training)
    return _Dropout.apply(x, p)  # without autograd recording, just its forward


class Dropout(nn.Dropout):
    """`nn.Dropout` (same constructor, state and repr) running `dropout` above."""

    def forward(self, x: Tensor) -> Tensor:
        if self.inplace:
            return super().forward(x)
        return dropout(x, self.p, self.training)
