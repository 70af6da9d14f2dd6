"""One fused call for Linear + bias + activation at CPU inference.

`linear(x, layer, activation)` equals `activation(layer(x))` for activation in
{'none', 'relu', 'gelu'} (GELU exact, erf form, like `nn.GELU()`). In eager CPU inference on a
large fp32 input it runs as one oneDNN primitive, `torch.ops.mkldnn._linear_pointwise` (the
kernel inductor emits for the same pattern), which

- writes the output once: `F.linear` first broadcasts the bias into a new output buffer
  (`aten::copy_` in the profiler) and then accumulates the matmul onto it, and
- applies the activation in the matmul's epilogue, instead of reading and writing the whole
  `[rows, out]` tensor again (GELU on the FFN's 4D-wide hidden tensor is the largest such pass).

The primitive has a fixed cost per call (~15-25 us on one core here, against ~3 us for
`F.linear`) and a faster matmul on AMD CPUs, where MKL's sgemm does not take its AVX-512 code
path (`MKL_VERBOSE=1` names the generic one) while oneDNN does: ~1.8x the throughput at
100-400 rows x 64 x 256 on one core in isolation (~1.5x with two; less inside a forward, whose
other operators evict the GEMMs' operands). It pays off from about 2 M multiply-adds
(rows x in x out) per call, so smaller calls (`FUSED_MIN_WORK`) keep the plain path: at batch 1
(17 agents) the temporal encoder's GEMMs over 357 / 187 token rows are fused and the rest is
not; at batch 32 nearly every Linear is (`task=bench` measures both). The result is the same
function (outputs equal to float rounding, tested). Everywhere else the plain ops run: whenever
autograd records (training), under autocast (the primitive would ignore it), while tracing,
compiling or exporting (those graphs keep standard ops; inductor fuses them itself), off CPU,
or where oneDNN is missing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ACTIVATIONS: dict[str, object] = {"none": None, "relu": F.relu, "gelu": F.gelu}
# oneDNN's post-op names and their algorithm argument ("none" = exact erf GELU)
_POST_OPS: dict[str, tuple[str, str]] = {"none": ("none", ""), "relu": ("relu", ""),
                                         "gelu": ("gelu", "none")}
# multiply-adds per call (rows x in x out) from which the primitive beats F.linear (see the
# docstring; measured on one and two cores of an AMD EPYC)
FUSED_MIN_WORK = 2_500_000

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


def fused_active(x: Tensor, out_features: int) -> bool:
    """Whether `affine` takes the oneDNN path for input `x` and `out_features` outputs: eager
    CPU fp32 inference with oneDNN available, on a call of at least `FUSED_MIN_WORK`."""
    # the size test first: it is the one that fails for small inputs, and each test costs time;
    # a symbolic size (torch.export, dynamic compile) must not become a guard: plain path
    numel = x.numel()
    return (type(numel) is int and numel * out_features >= FUSED_MIN_WORK and x.dim() >= 2
            and _enabled and _ONEDNN and torch.backends.mkldnn.enabled
            and not torch.is_grad_enabled() and x.device.type == "cpu"
            and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
            and not torch.jit.is_tracing() and not torch.jit.is_scripting()
            and not torch.compiler.is_compiling() and not torch.compiler.is_exporting())


_PLAIN = (nn.Linear, nn.LayerNorm)


def weight_and_bias(module: nn.Module) -> tuple[Tensor, Tensor | None]:
    """`(module.weight, module.bias)` of a Linear or LayerNorm, read from its parameter dict when
    it is exactly that class: attribute access on a Module runs the Python `__getattr__` (a
    forward reads ~150 of them). A subclass (a parametrized layer makes one) or a layer whose
    weight is not a registered parameter goes through the attributes."""
    if type(module) in _PLAIN:
        params = module._parameters
        weight = params.get("weight")
        if weight is not None:
            return weight, params.get("bias")
    return module.weight, module.bias


def linear(x: Tensor, layer: nn.Linear, activation: str = "none") -> Tensor:
    """activation(layer(x)): x [..., in] -> [..., out]."""
    weight, bias = weight_and_bias(layer)
    return affine(x, weight, bias, activation)


def affine(x: Tensor, weight: Tensor, bias: Tensor | None, activation: str = "none") -> Tensor:
    """activation(x W^T + b): x [..., in], weight [out, in], bias [out] or None -> [..., out]."""
    if fused_active(x, weight.shape[0]) and weight.dtype == torch.float32:
        attr, algorithm = _POST_OPS[activation]
        return _primitive(x, weight, bias, attr, [], algorithm)
    y = F.linear(x, weight, bias)
    if activation == "none":
        return y
    return ACTIVATIONS[activation](y)
