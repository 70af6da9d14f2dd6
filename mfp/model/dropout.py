"""Dropout with the distribution of `F.dropout` at a fraction of its CPU cost.

`dropout(x, p, training)` zeroes each element with probability p and scales the others by
1 / (1 - p), independently; `add_dropout(base, x, p, training)` is `base + dropout(x, ...)`, the
residual connection of a transformer block, and `gelu_dropout(x, p, training)` is
`dropout(F.gelu(x), ...)`, the FFN's hidden layer. PyTorch's CPU dropout draws one random number per
element (`bernoulli_`, ~8-10 ns an element on the 2-core AMD EPYC measured), and in a training
step at batch 64 its 32 calls (four per attention block: the attention map, the FFN's 4D-wide
hidden tensor and both residual branches) took about a quarter of the step. Two faster paths:

- **The kernel** (`dropout_kernel.c`, built with the other kernels by `mfp.model.native`; eager
  CPU fp32 wherever `native.eligible` holds): the mask is a hash of a seed and each element's
  index, computed where it is used. The forward (with the residual add, or the GELU before
  it) and the backward are one pass each, and autograd saves only the seed (and GELU's
  input, which `F.gelu` saves too). Each element's drop decision uses 24 uniform bits (p
  resolved to 2^-24).
- **Composed** (CPU without the kernel): each 64-bit draw of torch's generator (`random_` on
  int64, 63 random bits) is cut into four 15-bit uniforms, and an element is dropped when its
  uniform falls below round(p * 2^15) (p resolved to 2^-15: 0.1 -> 0.100006). Autograd keeps
  the boolean mask (one byte per element; `F.dropout` on CPU keeps a float one).

Both draw from torch's default generator (the kernel its seed), so seeding (`seed_everything`)
and activation checkpointing (which saves and restores the generator state) replay the same
masks. Off CPU, or while tracing, compiling or exporting, `F.dropout` runs (those paths fuse or
own their random numbers).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mfp.model import native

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


class _HashedDropout(torch.autograd.Function):
    """`base + dropout(x)` (or `dropout(x)` without `base`) by the kernel; autograd saves the
    seed, and the backward is the same kernel on the gradient."""

    @staticmethod
    def forward(ctx, x: Tensor, base: Tensor | None, p: float) -> Tensor:
        seed = native.dropout_seed(p)
        x = x.contiguous()
        base = None if base is None else base.contiguous()
        ctx.p, ctx.seed, ctx.has_base = p, seed, base is not None
        return native.dropout_into(torch.empty_like(x), x, base, p, seed)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, Tensor | None, None]:
        grad = grad.contiguous()
        grad_x = native.dropout_into(torch.empty_like(grad), grad, None, ctx.p, ctx.seed)
        return grad_x, grad if ctx.has_base else None, None


class _GeluDropout(torch.autograd.Function):
    """`dropout(GELU(x))` by the kernel; autograd saves GELU's input (as `F.gelu` does) and the
    seed."""

    @staticmethod
    def forward(ctx, x: Tensor, p: float) -> Tensor:
        seed = native.dropout_seed(p)
        x = x.contiguous()
        ctx.save_for_backward(x)
        ctx.p, ctx.seed = p, seed
        return native.gelu_dropout_into(torch.empty_like(x), x, p, seed)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        (x,) = ctx.saved_tensors
        grad = grad.contiguous()
        return native.gelu_dropout_backward_into(torch.empty_like(x), x, grad, ctx.p,
                                                 ctx.seed), None


def _fast_path(x: Tensor) -> bool:
    return (x.device.type == "cpu" and x.is_floating_point() and not torch.jit.is_tracing()
            and not torch.jit.is_scripting() and not torch.compiler.is_compiling()
            and not torch.compiler.is_exporting())


def _kernel(x: Tensor, p: float, training: bool) -> bool:
    """Whether the kernel runs this dropout (`native.eligible` covers device, dtype and
    graph capture; p = 0 and p = 1 are the plain paths' special cases)."""
    return training and 0.0 < p < 1.0 and native.eligible(x)


def dropout(x: Tensor, p: float, training: bool = True) -> Tensor:
    """`F.dropout(x, p, training)` in distribution (see the module docstring)."""
    if not training or p == 0.0:
        return x
    if _kernel(x, p, training):
        return _HashedDropout.apply(x, None, p)
    if p == 1.0 or not _fast_path(x):
        return F.dropout(x, p, training)
    return _Dropout.apply(x, p)  # without autograd recording, just its forward


def add_dropout(base: Tensor, x: Tensor, p: float, training: bool = True) -> Tensor:
    """`base + dropout(x, p, training)`: with the kernel, one pass (and one in backward);
    `base` and `x` of one shape."""
    if _kernel(x, p, training) and base.shape == x.shape and base.dtype == x.dtype:
        return _HashedDropout.apply(x, base, p)
    return base + dropout(x, p, training)


def gelu_dropout(x: Tensor, p: float, training: bool = True) -> Tensor:
    """`dropout(F.gelu(x), p, training)` (exact GELU): with the kernel, one pass (and one in
    backward), GELU and its slope to an absolute error of ~2e-7 max(1, |x|), as accurate as
    `F.gelu` in float32."""
    if _kernel(x, p, training):
        return _GeluDropout.apply(x, p)
    return dropout(F.gelu(x), p, training)


class Dropout(nn.Dropout):
    """`nn.Dropout` (same constructor, state and repr) running `dropout` above."""

    def forward(self, x: Tensor) -> Tensor:
        if self.inplace:
            return super().forward(x)
        return dropout(x, self.p, self.training)
