import pytest
import torch

from mfp.model.attention import ATTENTION_MODES
from mfp.model.spatial import ModeQueryDecoder, SocialEncoder

D = 16


def _nodes(b: int = 2, a: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    nodes = torch.randn(b, a, D)
    mask = torch.ones(b, a, dtype=torch.bool)
    mask[1, 4:] = False
    return nodes, mask


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_social_padding_changes_nothing(mode: str) -> None:
    enc = SocialEncoder(D, heads=2, layers=2, mode=mode, gate_hidden=8).eval()
    nodes, mask = _nodes()
    padded = torch.cat([nodes, torch.randn(2, 3, D) * 50], 1)
    padded_mask = torch.cat([mask, torch.zeros(2, 3, dtype=torch.bool)], 1)
    out = enc(nodes, mask)
    assert out.shape == nodes.shape
    torch.testing.assert_close(enc(padded, padded_mask)[:, :6][mask], out[mask], atol=1e-5,
                               rtol=1e-5)


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_social_is_permutation_equivariant(mode: str) -> None:
    enc = SocialEncoder(D, heads=2, layers=2, mode=mode, gate_hidden=8).eval()
    nodes = torch.randn(1, 7, D)
    mask = torch.ones(1, 7, dtype=torch.bool)
    perm = torch.randperm(7)
    torch.testing.assert_close(enc(nodes, mask)[:, perm], enc(nodes[:, perm], mask), atol=1e-5,
                               rtol=1e-5)


@pytest.mark.parametrize("k", [1, 5, 6, 10])
@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_mode_queries_shape_padding_and_permutation(k: int, mode: str) -> None:
    dec = ModeQueryDecoder(D, k, heads=2, layers=2, mode=mode, gate_hidden=8).eval()
    nodes, mask = _nodes()
    out = dec(nodes, mask, anchor=nodes[:, 0])
    assert out.shape == (2, k, D)
    padded = torch.cat([nodes, torch.randn(2, 3, D) * 50], 1)
    padded_mask = torch.cat([mask, torch.zeros(2, 3, dtype=torch.bool)], 1)
    torch.testing.assert_close(dec(padded, padded_mask, anchor=nodes[:, 0]), out, atol=1e-5,
                               rtol=1e-5)
    perm = torch.randperm(6)
    torch.testing.assert_close(dec(nodes[:, perm], mask[:, perm], anchor=nodes[:, 0]), out,
                               atol=1e-5, rtol=1e-5)


def test_modes_start_distinct_and_follow_the_anchor() -> None:
    dec = ModeQueryDecoder(D, 6, heads=2, layers=2).eval()
    nodes, mask = _nodes()
    out = dec(nodes, mask, anchor=nodes[:, 0])
    assert torch.cdist(out[0], out[0]).fill_diagonal_(1.0).min() > 1e-2
    assert not torch.allclose(out, dec(nodes, mask, anchor=nodes[:, 1]), atol=1e-4)
