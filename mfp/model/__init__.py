"""The network: plain nn.Modules, no Lightning or Hydra (see each module's docstring)."""

from mfp.model.attention import ATTENTION_MODES, SelectiveAttention, build_attention_mask
from mfp.model.baselines import ConstantVelocity
from mfp.model.decoder import MultimodalHead
from mfp.model.frequency import HistoryEmbedding, MoEFrequencyFilter
from mfp.model.network import FILTERS, MFPNet
from mfp.model.spatial import ModeQueryDecoder, SocialEncoder
from mfp.model.temporal import TemporalBranch, TemporalEncoder
from mfp.model.trend import TrendPatcher

__all__ = [
    "ATTENTION_MODES",
    "FILTERS",
    "ConstantVelocity",
    "HistoryEmbedding",
    "MFPNet",
    "ModeQueryDecoder",
    "MoEFrequencyFilter",
    "MultimodalHead",
    "SelectiveAttention",
    "SocialEncoder",
    "TemporalBranch",
    "TemporalEncoder",
    "TrendPatcher",
    "build_attention_mask",
]
