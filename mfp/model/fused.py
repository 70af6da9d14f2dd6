"""One fused call for Linear + bias + activation at CPU inference.

`linear(x, layer, activation)` equals `activation(layer(x))` for activation in
{'none', 'relu', 'gelu'} (GELU exact, erf form, like `nn.GELU()`). In eager CPU inference on a
large fp32 input it runs as one oneDNN primitive, `torch.ops.mkldnn._linear_pointwise` (the
kernel inductor emits for the same pattern), which

- writes the output once: `F.linear` first broadcasts the bias into a new output buffer
  (`aten::copy_` in the profiler) and then accumulates the matmul onto it, and
- applies the activation in the matmul's epilogue, instead of reading and writing the whole
  `[rows, out]` tensor again (GELU on the FFN's 4D-wide hidden tensor is the largest such pass).

The primitive has a fixed cost per call that only pays off on many rows (batch 32 x 17
agents x 21 tokens has 11,424; batch 1 has 357), so inputs below `FUSED_MIN_ROWS` keep the plain
path (`task=bench` measures both). The result is the same function (outputs equal to float
rounding, tested). Everywhere else the plain ops run: whenever autograd records (training),
under autocast (the primitive would ignore it), while tracing, compiling or exporting (those
graphs keep standard ops; inductor fuses them itself), off CPU, or where oneDNN is missing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ACTIVATIONS: dict[str, object] = {"none": None, "relu": F.relu, "gelu": F.gelu}
# oneDNN's post-op names and their algorithm argument ("none" = exact erf GELU)
_POST_OPS: dict[str, tuple[str, str]] = {"none": ("none", ""), "relu": ("relu", ""),
                                         "gelu": ("gelu", "none")}
# rows (all axes but the last) from which the primitive beats F.linear (see the docstring)
FUSED_MIN_ROWS = 2048

_ONEDNN = (torch.backends.mkldnn.is_available()
           and hasattr(torch.ops.mkldnn, "_linear_pointwise"))
_primitive = torch.ops.mkldnn._linear_pointwise if _ONEDNN else None
_enabled = True


def set_fused(enabled: bool) -> bool:
    """Turn the fused path on or off for this process (benchmarks compare both); returns the
    previous setting."""
    global _enabled
    previous, _enabled = _enabled, bool(enabled)
    return previous


def fused_active(x: Tensor) -> bool:
    """Whether `linear` takes the oneDNN path for input `x`."""
    # the size test first: it is the one that fails at small batches, and each test costs time;
    # a symbolic size (torch.export, dynamic compile) must not become a guard: plain path
    numel = x.numel()
    return (type(numel) is int and numel >= FUSED_MIN_ROWS * x.shape[-1] and x.dim() >= 2
            and _enabled and _ONEDNN and torch.backends.mkldnn.enabled
            and not torch.is_grad_enabled() and x.device.type == "cpu"
            and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
            and not torch.jit.is_tracing() and not torch.jit.is_scripting()
            and not torch.compiler.is_compiling() and not torch.compiler.is_exporting())


def linear(x: Tensor, layer: nn.Linear, activation: str = "none") -> Tensor:
    """activation(layer(x)): x [..., in] -> [..., out]."""
    return affine(x, layer.weight, layer.bias, activation)


def affine(x: Tensor, weight: Tensor, bias: Tensor | None, activation: str = "none") -> Tensor:
    """activation(x W^T + b): x [..., in], weight [out, in], bias [out] or None -> [..., out]."""
    if fused_active(x) and weight.dtype == torch.float32:
        attr, algorithm = _POST_OPS[activation]
        return _primitive(x, weight, bias, attr, [], algorithm)
    y = F.linear(x, weight, bias)
    act = ACTIVATIONS[activation]
    return y if act is None else act(y)
