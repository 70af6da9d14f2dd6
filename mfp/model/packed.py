"""Several Linear layers evaluated as one GEMM, with their parameters left where they are.

`PackedLinear(a, b, c)(x)` equals `torch.cat([a(x), b(x), c(x)], -1)`: the layers' weights are
stacked along the output axis (a layer without a bias contributes zeros to the stacked bias), so
one matmul replaces three. With `block_diagonal=True` each layer reads its own slice of the
input instead (`x = [x_a ; x_b ; x_c]`, the weight is block-diagonal), which packs the second
layers of parallel MLPs.

The layers keep their own parameters, so state_dicts, checkpoints, optimiser state and
per-parameter gradients are exactly those of the separate layers. The stacked tensors are built
from them on every call (a few small copies of the weights): a cached copy would have to notice
every way weights change, and writes through `param.data` (weight averaging, EMA swaps) leave no
trace a cache could see, so a stale copy would give silently wrong outputs.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mfp.model.fused import affine


class PackedLinear:
    """One GEMM for several Linear layers (see the module docstring).

    __call__(x [..., in], activation) -> [..., sum(out_i)]; `in` is the shared input width, or
    the sum of the layers' input widths with `block_diagonal=True`.
    """

    def __init__(self, *layers: nn.Linear, block_diagonal: bool = False) -> None:
        if not layers:
            raise ValueError("PackedLinear needs at least one layer")
        widths = {layer.in_features for layer in layers}
        if not block_diagonal and len(widths) != 1:
            raise ValueError(f"layers read different input widths {sorted(widths)}; pass "
                             "block_diagonal=True to give each its own input slice")
        self.layers = layers
        self.block_diagonal = block_diagonal
        self.sizes = [layer.out_features for layer in layers]

    def _pack(self) -> tuple[Tensor, Tensor]:
        weights = [layer.weight for layer in self.layers]
        if self.block_diagonal:
            # each weight padded with zeros to the full input width at its own column offset
            total = sum(w.shape[1] for w in weights)
            placed, start = [], 0
            for w in weights:
                placed.append(nn.functional.pad(w, (start, total - start - w.shape[1])))
                start += w.shape[1]
            weight = torch.cat(placed)
        else:
            weight = torch.cat(weights) if len(weights) > 1 else weights[0]
        biases = [layer.bias if layer.bias is not None
                  else layer.weight.new_zeros(layer.out_features) for layer in self.layers]
        bias = torch.cat(biases) if len(biases) > 1 else biases[0]
        return weight, bias

    def packed(self) -> tuple[Tensor, Tensor | None]:
        """The stacked (weight [sum out, in], bias [sum out])."""
        if len(self.layers) == 1 and not self.block_diagonal:  # nothing to stack
            return self.layers[0].weight, self.layers[0].bias
        return self._pack()

    def __call__(self, x: Tensor, activation: str = "none") -> Tensor:
        weight, bias = self.packed()
        return affine(x, weight, bias, activation)

    def split(self, y: Tensor) -> tuple[Tensor, ...]:
        """[..., sum(out_i)] -> one view per layer, [..., out_i]."""
        return y.split(self.sizes, dim=-1)
