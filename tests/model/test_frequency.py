import pytest
import torch

from mfp.model.frequency import (
    HistoryEmbedding,
    MoEFrequencyFilter,
    dft_matrices,
    fill_unobserved,
    uniform_bands,
)


def _series(n: int, t: int, c: int) -> torch.Tensor:
    return torch.randn(n, t, c, dtype=torch.float32) * 3.0 + torch.randn(n, 1, c)


@pytest.mark.parametrize("t", [1, 2, 5, 7, 20])
def test_dft_matrices_equal_torch_fft(t: int) -> None:
    x = torch.randn(3, t, 4)
    forward, inverse = dft_matrices(t)
    spec = torch.fft.rfft(x, dim=1)
    ours = forward @ x
    f = t // 2 + 1
    torch.testing.assert_close(ours[:, :f], spec.real, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ours[:, f:], spec.imag, atol=1e-5, rtol=1e-5)
    # a random (non-Hermitian-clean) spectrum: irfft drops the DC/Nyquist imaginary parts too
    y = torch.randn(3, 2 * f, 4)
    ref = torch.fft.irfft(torch.complex(y[:, :f], y[:, f:]), n=t, dim=1)
    torch.testing.assert_close(inverse @ y, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("bins", "n", "expected"), [(11, 3, 3), (3, 3, 2), (1, 3, 1), (6, 1, 1)])
def test_bands_partition_non_dc_bins(bins: int, n: int, expected: int) -> None:
    bands = uniform_bands(bins, n)
    assert bands.shape == (expected, bins)
    assert bands[:, 0].sum() == 0
    coverage = bands.sum(0)
    assert torch.equal(coverage[1:], torch.ones(bins - 1))  # every AC bin in exactly one band
    sizes = bands.sum(1)
    if bins > 1:
        assert sizes.max() - sizes.min() <= 1  # uniform


@pytest.mark.parametrize("t", [20, 7, 5])
def test_uniform_gates_attenuate_deviation_by_n(t: int) -> None:
    filt = MoEFrequencyFilter(t, num_experts=3)
    x = _series(4, t, 6)
    n = filt.num_experts
    gates = torch.full((4, n), 1.0 / n)
    mu = x.mean(1, keepdim=True)
    torch.testing.assert_close(filt(x, gates), mu + (x - mu) / n, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("t", [20, 9])
def test_one_hot_gate_is_band_limited_reconstruction(t: int) -> None:
    filt = MoEFrequencyFilter(t, num_experts=3)
    x = _series(2, t, 5)
    mu = x.mean(1, keepdim=True)
    spec = torch.fft.rfft(x - mu, dim=1)
    outputs = []
    for e in range(filt.num_experts):
        gates = torch.zeros(2, filt.num_experts)
        gates[:, e] = 1.0
        expected = mu + torch.fft.irfft(spec * filt.bands[e][None, :, None], n=t, dim=1)
        out = filt(x, gates)
        torch.testing.assert_close(out, expected, atol=1e-4, rtol=1e-4)
        outputs.append(out)
    # the bands partition the spectrum: their reconstructions add back to the input (odd T too)
    total = sum(outputs) - (filt.num_experts - 1) * mu
    torch.testing.assert_close(total, x, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("t", [5, 7, 20, 1])
def test_single_expert_is_identity(t: int) -> None:
    filt = MoEFrequencyFilter(t, num_experts=1)
    x = _series(3, t, 4)
    torch.testing.assert_close(filt(x), x, atol=1e-5, rtol=1e-5)


def test_gates_are_per_agent_softmax_and_change_output() -> None:
    filt = MoEFrequencyFilter(20, num_experts=3)
    torch.nn.init.normal_(filt.gate.weight, std=0.5)
    x = _series(8, 20, 4)
    spec = filt.dft @ ((x - x.mean(1, keepdim=True)) / x.std(1, keepdim=True, correction=0))
    gates = filt.expert_gates(spec)
    assert gates.shape == (8, 3)
    torch.testing.assert_close(gates.sum(-1), torch.ones(8))
    assert gates.std(0).max() > 1e-3  # the gate depends on the agent's spectrum
    assert not torch.allclose(filt(x), filt(x, torch.full((8, 3), 1 / 3)))


def test_gate_is_scale_invariant_and_constant_series_are_safe() -> None:
    filt = MoEFrequencyFilter(20, num_experts=3)
    torch.nn.init.normal_(filt.gate.weight, std=1.0)
    x = _series(3, 20, 4)
    mu = x.mean(1, keepdim=True)
    torch.testing.assert_close(filt(mu + 10 * (x - mu)), mu + 10 * (filt(x) - mu), atol=1e-4,
                               rtol=1e-4)
    const = torch.ones(2, 20, 4, requires_grad=True)
    out = filt(const)
    out.sum().backward()
    torch.testing.assert_close(out, const.detach())
    assert torch.isfinite(const.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in filt.parameters())


def test_fill_unobserved_back_and_forward_fills() -> None:
    hist = torch.arange(1.0, 7.0).view(1, 6, 1).repeat(3, 1, 1)
    mask = torch.tensor([
        [False, False, True, True, False, True],  # leading gap and an inner gap
        [True] * 6,
        [False] * 6,  # padding agent
    ])
    filled = fill_unobserved(hist, mask)[..., 0]
    assert filled[0].tolist() == [3, 3, 3, 4, 4, 6]
    assert filled[1].tolist() == [1, 2, 3, 4, 5, 6]
    assert filled[2].tolist() == [1] * 6


def test_unobserved_values_never_reach_the_embedding() -> None:
    embed = HistoryEmbedding(4, 8)
    hist = torch.randn(5, 20, 4)
    mask = torch.rand(5, 20) > 0.4
    mask[:, -1] = True
    garbage = torch.where(mask[..., None], hist, torch.randn_like(hist) * 100)
    torch.testing.assert_close(embed(hist, mask), embed(garbage, mask))


@pytest.mark.parametrize("t", [20, 9, 5])
def test_mixing_matrix_equals_gated_spectrum_through_torch_fft(t: int) -> None:
    """Arbitrary per-agent gates: the one [T, T] matrix per agent is mu + irFFT(sum_i W_i M_i X)
    of the normalised series, times sigma (the definition, through torch.fft)."""
    filt = MoEFrequencyFilter(t, num_experts=3)
    x = _series(4, t, 6)
    gates = torch.rand(4, filt.num_experts).softmax(-1)
    mu = x.mean(1, keepdim=True)
    sigma = (x.var(1, keepdim=True, correction=0) + filt.eps).sqrt()
    spec = torch.fft.rfft((x - mu) / sigma, dim=1)  # [B', F, C]
    gain = (gates @ filt.bands).unsqueeze(-1)  # [B', F, 1]
    expected = mu + sigma * torch.fft.irfft(spec * gain, n=t, dim=1)
    torch.testing.assert_close(filt(x, gates), expected, atol=1e-5, rtol=1e-5)
