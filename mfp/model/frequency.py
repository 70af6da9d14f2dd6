"""The MoE-based frequency-domain filter (paper section III-B), and the history embedding it
runs on.

`HistoryEmbedding`: unobserved steps are filled from observed ones (leading steps back-filled
with the first observation, gaps forward-filled with the last one), then an MLP embeds every
step: hist `[B', T_h, F]` -> E `[B', T_h, C]` (`B' = B * A` agent sequences, `C` the hidden width).
Filling before the FFT keeps padding from injecting a fake step edge (high-frequency energy) into
the spectrum and the gate; the attention later masks the filled steps out.

`MoEFrequencyFilter`: E `[B', T_h, C]` -> E_out `[B', T_h, C]`. Per agent and channel, with
`mu`, `sigma` the mean and (population) standard deviation over time:

    X   = rFFT_t((E - mu) / sigma)                       [B', F, C],  F = T_h // 2 + 1
    G   = mean_c |X|                                      [B', F]      (paper eq. for G)
    W   = softmax(Linear(G))                              [B', N]      (paper eq. for W)
    Y   = sum_i W_i * (M_i . X)                           masked spectra, weighted
    out = irFFT(Y, n = T_h) * sigma + mu

Open choices resolved (method.md section 1):
- Bands are fixed, uniform and non-trainable: the reference code's "learnable" boundaries get no
  gradient. They partition the non-DC bins 1..F-1 (`edges_k = 1 + floor(k (F-1) / N)`), because
  the mean is removed before and restored after the transform: a DC-only expert would carry
  nothing. N is therefore clamped to F - 1 (T_h = 5 gives F = 3 and at most 2 experts); with
  no non-DC bin (T_h = 1) the filter is the identity. The paper does not say this happens, so
  the filter logs a warning when it does, and `num_experts` is the effective count (the run
  record's `filter_experts`).
- Instance normalisation as in the FreqMoE reference (population variance + 1e-5, so T_h = 1 and
  constant series are safe). It makes the gate scale-invariant; because the mixing is linear,
  sigma cancels in the output, which is `mu + sum_i W_i P_i (E - mu)` with `P_i` the band-i
  projection. Uniform gates therefore give `mu + (E - mu) / N` (the reference's 1/N
  attenuation is kept; the next layers absorb the scale).
- The gate is a single Linear(F, N), as the paper writes (the reference uses a 2-layer MLP);
  one gate vector per agent, shared across channels and bins.
- rFFT and irFFT(n = T_h) are applied as exact real DFT matrices: T_h is at most a few dozen
  steps, where a matmul is faster than an FFT call, and the graph stays plain matmuls for
  export. Tests check them against `torch.fft.rfft` / `torch.fft.irfft`.
- `|X|` uses `sqrt(re^2 + im^2 + 1e-12)` so the gradient stays finite at the (zero) DC bin.

Speed: the forward never normalises. sigma cancels in the output, the DC bin carries mu
through the transform pair, and the gate's normalised magnitudes come from the raw spectrum with
Parseval's sigma^2 (`expert_gates`). The masks partition the bins, so for given gates the whole
filter is one [T_h, T_h] matrix per agent, `P_dc + sum_i W_i P_i` (one addmm from the
precomputed band projections), applied with one batched matmul: the same function (tests pin it
to the definition above) without the inverse transform's [B', 2F, C] spectrum.
"""

from __future__ import annotations

import logging
import math

import torch
from torch import Tensor, nn

from mfp.model.attention import lower_triangle
from mfp.model.layers import MLP

log = logging.getLogger(__name__)


def fill_unobserved(hist: Tensor, hist_mask: Tensor) -> Tensor:
    """Replace unobserved steps with the last earlier observation, or the first observation
    for steps before it. Fully unobserved sequences keep step 0 (zeros for padding).

    hist [..., T, F], hist_mask [..., T] bool -> [..., T, F]
    """
    t = hist.shape[-2]
    steps = torch.arange(t, device=hist.device)
    earlier = lower_triangle(t, hist.device)  # [t, s]: s <= t
    # last observed step at or before each step, -1 before the first observation (a masked
    # max rather than cummax, which ONNX has no operator for)
    last_seen = torch.where(hist_mask.unsqueeze(-2) & earlier, steps, -1).amax(dim=-1)
    # int32, not a byte type: inductor's vectorised CPU argmax over bytes is wrong (AVX-512)
    first_seen = hist_mask.to(torch.int32).argmax(dim=-1, keepdim=True)  # [..., 1]
    # last_seen >= first_seen wherever it is defined, so the maximum picks the fill source
    source = torch.maximum(last_seen, first_seen)
    return hist.gather(-2, source.unsqueeze(-1).expand(hist.shape))


class HistoryEmbedding(nn.Module):
    """Fill unobserved steps, then embed each step with an MLP.

    forward(hist [B', T_h, F], hist_mask [B', T_h]) -> [B', T_h, C]
    """

    def __init__(self, in_features: int, channels: int) -> None:
        super().__init__()
        self.mlp = MLP(in_features, channels, channels)

    def forward(self, hist: Tensor, hist_mask: Tensor) -> Tensor:
        return self.mlp(fill_unobserved(hist, hist_mask))


def dft_matrices(length: int) -> tuple[Tensor, Tensor]:
    """Real matrices of rFFT and irFFT(n=length) on the stacked [real; imaginary] spectrum.

    Returns forward [2F, T] (X = forward @ x) and inverse [T, 2F] (x = inverse @ X).
    """
    forward, inverse = dft_matrices_f64(length)
    return forward.float(), inverse.float()


def dft_matrices_f64(length: int) -> tuple[Tensor, Tensor]:
    """`dft_matrices` in float64 (for products of them built once)."""
    bins = length // 2 + 1
    f = torch.arange(bins, dtype=torch.float64)[:, None]
    t = torch.arange(length, dtype=torch.float64)[None, :]
    angle = 2 * math.pi * f * t / length  # [F, T]
    forward = torch.cat([angle.cos(), -angle.sin()], dim=0)
    # irFFT counts every bin but DC and Nyquist twice (Hermitian symmetry).
    weight = torch.full((bins, 1), 2.0, dtype=torch.float64)
    weight[0] = 1.0
    if length % 2 == 0:
        weight[-1] = 1.0
    inverse = torch.cat([weight * angle.cos(), -weight * angle.sin()], dim=0).T / length
    return forward, inverse


def uniform_bands(bins: int, num_experts: int) -> Tensor:
    """[N, F] 0/1 masks: N uniform, non-overlapping bands covering bins 1..F-1."""
    ac_bins = bins - 1
    n = max(1, min(num_experts, ac_bins))
    masks = torch.zeros(n, bins)
    for k in range(n):
        lo = 1 + (k * ac_bins) // n
        hi = 1 + ((k + 1) * ac_bins) // n
        masks[k, lo:hi] = 1.0
    return masks


class MoEFrequencyFilter(nn.Module):
    """Mixture of band-mask experts over the rFFT of each channel (see the module docstring).

    forward(e [B', T_h, C], gates [B', N] or None) -> [B', T_h, C]; `gates` overrides the
    learned gate (used by tests and analysis).
    """

    def __init__(self, seq_len: int, num_experts: int = 3, eps: float = 1e-5) -> None:
        super().__init__()
        self.seq_len = seq_len
        self.bins = seq_len // 2 + 1
        self.eps = eps
        bands = uniform_bands(self.bins, num_experts)
        dc = torch.zeros(self.bins)
        dc[0] = 1.0
        forward, inverse = dft_matrices_f64(seq_len)
        self.register_buffer("dft", forward.float(), persistent=False)
        self.register_buffer("bands", bands, persistent=False)
        # Parseval weights of the non-DC bins (w_f / T^2), and the non-DC indicator [F, 1]
        weight = torch.full((self.bins,), 2.0)
        weight[0] = 0.0
        if seq_len % 2 == 0 and self.bins > 1:
            weight[-1] = 1.0
        self.register_buffer("parseval", weight / seq_len**2, persistent=False)
        self.register_buffer("ac", (1.0 - dc).unsqueeze(-1), persistent=False)
        self.num_experts = bands.shape[0]
        if self.num_experts < num_experts:
            log.warning("MoE frequency filter: %d experts configured, but T_h = %d steps have %d "
                        "non-DC frequency bin(s), so %d single-band expert(s) are used",
                        num_experts, seq_len, self.bins - 1, self.num_experts)
        self.gate = nn.Linear(self.bins, self.num_experts)

        # For given gates the filter is linear in E: out = (P_dc + sum_i W_i P_i) E, with the
        # [T, T] band projections P_i = irFFT diag(M_i) rFFT and P_dc the mean over time (the DC
        # bin), composed once in float64.
        def projection(mask: Tensor) -> Tensor:
            gain = torch.cat([mask, mask]).double().unsqueeze(-1)  # [2F, 1], real and imaginary
            return (inverse @ (gain * forward)).flatten().float()

        self.register_buffer("band_projections", torch.stack([projection(m) for m in bands]),
                             persistent=False)  # [N, T * T]
        self.register_buffer("mean_projection", projection(dc), persistent=False)  # [T * T]

    def expert_gates(self, spectrum: Tensor) -> Tensor:
        """softmax(Linear(mean_c |X|)) with X the spectrum of the instance-normalised series,
        from the spectrum of the raw series, spectrum [B', 2F, C] -> [B', N].

        Normalising rescales every non-DC bin by 1 / sigma and zeroes the DC bin, and sigma^2 is
        the power of the non-DC bins (Parseval: var = sum_f w_f |X_f|^2 / T^2, w_f = 2 but 1 at
        Nyquist), so |X_norm,f| = sqrt(|X_f|^2 / (var + eps) + 1e-12) needs no pass over time."""
        # float32 and no matmul (which fp16 autocast would run in half): |X|^2 of an embedded
        # history overflows fp16's 65504, and inf / inf would make every gate NaN
        re, im = spectrum[..., : self.bins, :].float(), spectrum[..., self.bins :, :].float()
        power = re.square() + im.square()  # [B', F, C]
        var = (self.parseval.unsqueeze(-1) * power).sum(dim=-2, keepdim=True)  # [B', 1, C]
        magnitude = (power * self.ac / (var + self.eps) + 1e-12).sqrt().mean(dim=-1)
        return self.gate(magnitude).softmax(dim=-1)

    def forward(self, e: Tensor, gates: Tensor | None = None) -> Tensor:
        # Same function as mu + sigma * irFFT(Y) on the normalised series (module docstring),
        # computed without normalising: the mixture is linear, so sigma cancels, and the DC bin
        # (gain 1, no band covers it) carries mu through the transform pair unchanged. Masks
        # partition the bins, so the mixture is one [T, T] matrix per agent.
        if gates is None:
            gates = self.expert_gates(self.dft @ e)  # spectrum [B', 2F, C]
        t = self.seq_len
        mixing = torch.addmm(self.mean_projection, gates, self.band_projections)  # [B', T*T]
        return torch.bmm(mixing.view(-1, t, t), e)
