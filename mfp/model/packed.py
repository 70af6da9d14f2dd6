"""Several Linear layers evaluated as one GEMM, with their parameters left where they are.

`PackedLinear(a, b, c)(x)` equals `torch.cat([a(x), b(x), c(x)], -1)`: the layers' weights are
stacked along the output axis (a layer without a bias contributes zeros to the stacked bias), so
one matmul replaces three.

The layers keep their own Parameter objects, so state_dicts, checkpoints, optimiser state and
per-parameter gradients are exactly those of the separate layers. Where autograd records (and
while tracing, compiling or exporting) the stacked tensors are built from the parameters on
every call. In eager inference they cost nothing: a `PackedLinear` re-seats
its layers' parameters as consecutive row blocks of one weight and one bias tensor
(`param.data` becomes a view), so the stacked weight is that tensor itself. Every write to a
parameter, in place or through `param.data` (optimiser steps, `load_state_dict`, weight
averaging, EMA swaps), lands in the shared storage, so nothing can go stale; a parameter given
new storage (`.to(dtype)`, `param.data = other`, `load_state_dict(assign=True)`, `deepcopy`) no
longer sits at its place in the shared tensor, which each call checks (one pointer comparison
per parameter), and is then stacked afresh like in training.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mfp.model.fused import affine


def _stacking() -> bool:
    """Whether the stacked tensors must be built from the parameters: autograd records, or a
    tracer / compiler / exporter wants plain ops (and no pointer test)."""
    return (torch.is_grad_enabled() or torch.jit.is_tracing() or torch.jit.is_scripting()
            or torch.compiler.is_compiling() or torch.compiler.is_exporting())


class PackedLinear:
    """One GEMM for several Linear layers (see the module docstring).

    __call__(x [..., in], activation) -> [..., sum(out_i)], `in` the layers' shared input width.
    """

    def __init__(self, *layers: nn.Linear, _shared: tuple[Tensor, Tensor] | None = None) -> None:
        if not layers:
            raise ValueError("PackedLinear needs at least one layer")
        widths = {layer.in_features for layer in layers}
        if len(widths) != 1:
            raise ValueError(f"layers read different input widths {sorted(widths)}")
        self.layers = layers
        self.sizes = [layer.out_features for layer in layers]
        self._shared: tuple[Tensor, Tensor] | None = None
        # (the layer's parameter dict, name, byte offset in the shared weight or bias; None for
        # a bias the layer does not have)
        self._places: list[tuple[dict, str, int | None]] = []
        if len(layers) > 1:
            self._share(_shared)

    def _share(self, shared: tuple[Tensor, Tensor] | None) -> None:
        """Make the layers' parameters row blocks of one weight [sum out, in] and one bias
        [sum out] (`shared`: those tensors, already holding them, for `part`)."""
        first = self.layers[0].weight
        if shared is None:
            # of the parameters' kind: plain tensors (the parameters may train on them), even
            # when built in inference mode, unless the parameters are inference tensors
            with torch.no_grad(), torch.inference_mode(first.is_inference()):
                weight = torch.cat([layer.weight.detach() for layer in self.layers])
                bias = torch.cat([layer.bias.detach() if layer.bias is not None
                                  else first.new_zeros(layer.out_features)
                                  for layer in self.layers])
        else:
            weight, bias = shared
        row = 0
        for layer in self.layers:
            rows = slice(row, row + layer.out_features)
            if shared is None:
                layer.weight.data = weight[rows]
                if layer.bias is not None:
                    layer.bias.data = bias[rows]
            size = weight.element_size()
            self._places.append((layer._parameters, "weight", row * weight.shape[1] * size))
            self._places.append((layer._parameters, "bias",
                                 row * size if layer.bias is not None else None))
            row += layer.out_features
        self._shared = weight, bias

    def part(self, start: int, stop: int) -> PackedLinear:
        """The `PackedLinear` of layers[start:stop], sharing this one's storage."""
        rows = slice(sum(self.sizes[:start]), sum(self.sizes[:stop]))
        shared = None if self._shared is None else tuple(t[rows] for t in self._shared)
        return PackedLinear(*self.layers[start:stop], _shared=shared)

    def _intact(self) -> bool:
        """Every parameter still a view at its place in the shared tensors."""
        weight, bias = self._shared
        bases = {"weight": weight.data_ptr(), "bias": bias.data_ptr()}
        for params, name, offset in self._places:
            param = params[name]
            if offset is None:
                if param is not None:
                    return False
            elif param is None or param.data_ptr() != bases[name] + offset:
                return False
        return True

    def _pack(self) -> tuple[Tensor, Tensor]:
        weight = torch.cat([layer.weight for layer in self.layers])
        biases = [layer.bias if layer.bias is not None
                  else layer.weight.new_zeros(layer.out_features) for layer in self.layers]
        return weight, torch.cat(biases)

    def packs(self, layers) -> bool:
        """Whether this packs exactly `layers` (the same modules, in order): a module that
        replaced one of its layers (`attn.q = nn.Linear(...)`) must pack the new one."""
        return len(layers) == len(self.layers) and all(
            now is packed for now, packed in zip(layers, self.layers))

    def packed(self) -> tuple[Tensor, Tensor | None]:
        """The stacked (weight [sum out, in], bias [sum out])."""
        if len(self.layers) == 1:  # nothing to stack
            return self.layers[0].weight, self.layers[0].bias
        if self._shared is not None and not _stacking() and self._intact():
            return self._shared
        return self._pack()

    def __call__(self, x: Tensor, activation: str = "none") -> Tensor:
        weight, bias = self.packed()
        return affine(x, weight, bias, activation)

    def split(self, y: Tensor) -> tuple[Tensor, ...]:
        """[..., sum(out_i)] -> one view per layer, [..., out_i]."""
        return y.split_with_sizes(self.sizes, dim=-1)
