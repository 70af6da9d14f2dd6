"""mfp.model.layers: the block's functional calls (norms and FFN without module calls, no
dropout calls in eval mode) are the composed modules' function, and dropout still acts in
training."""

from __future__ import annotations

import pytest
import torch

from mfp.model.attention import build_attention_mask
from mfp.model.layers import AttentionBlock


def _composed(block: AttentionBlock, x, mask, context=None):
    """The block written with its modules, dropout included (the layout the docstring gives)."""
    q = block.norm_q(x)
    kv = q if context is None else block.norm_kv(context)
    x = x + block.drop(block.attn(q, kv, mask))
    return x + block.drop(block.ffn(block.norm_ff(x)))


@pytest.mark.parametrize("cross", [False, True])
@pytest.mark.parametrize("mode", ["selective", "dense"])
def test_block_equals_its_modules_in_eval_and_without_dropout(cross: bool, mode: str) -> None:
    torch.manual_seed(0)
    block = AttentionBlock(16, 2, mode, cross=cross, ffn_mult=2, gate_hidden=4, dropout=0.0)
    for norm in (block.norm_q, block.norm_ff, block.norm_kv):
        if norm is not None:  # off the identity init, so a skipped affine would show
            torch.nn.init.normal_(norm.weight)
            torch.nn.init.normal_(norm.bias)
    x, context = torch.randn(3, 5, 16), torch.randn(3, 7, 16) if cross else None
    keys = 7 if cross else 5
    mask = build_attention_mask(torch.ones(3, keys, dtype=torch.bool), heads=2)
    for train in (True, False):  # p = 0 in train mode takes the same path as eval
        block.train(train)
        torch.testing.assert_close(block(x, mask, context), _composed(block, x, mask, context))
        with torch.inference_mode():
            torch.testing.assert_close(block(x, mask, context), _composed(block, x, mask, context))


def test_dropout_still_acts_in_training() -> None:
    torch.manual_seed(0)
    block = AttentionBlock(16, 2, "selective", ffn_mult=2, gate_hidden=4, dropout=0.5)
    x = torch.randn(3, 5, 16)
    mask = build_attention_mask(torch.ones(3, 5, dtype=torch.bool), heads=2)
    block.train()
    a, b = block(x, mask), block(x, mask)
    assert not torch.allclose(a, b)
    torch.manual_seed(1)
    a = block(x, mask)
    torch.manual_seed(1)
    torch.testing.assert_close(a, _composed(block, x, mask))  # the same dropout draws
    block.eval()
    torch.testing.assert_close(block(x, mask), _composed(block, x, mask))
