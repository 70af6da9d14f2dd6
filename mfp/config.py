"""Structured-config schemas: typed fields so a mistyped key or a bad value fails at start.

Registered in Hydra's ConfigStore and used from the YAML tree's defaults lists
(`conf/config.yaml` uses `schema`, `conf/model/mfp.yaml` uses `net/mfp_schema`). With these,
`model.net.hiden=32` fails with Hydra's "Key 'hiden' not in ..." and
`model.net.temporal_attention=fancy` with "Invalid value 'fancy', expected one of [...]",
both naming the key, before any data is touched.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING


class Task(str, Enum):
    def __str__(self) -> str:  # interpolations such as ${task} in paths give the plain value
        return self.value

    train = "train"
    eval = "eval"
    predict = "predict"
    bench = "bench"
    export = "export"
    plot = "plot"


class Attention(str, Enum):
    def __str__(self) -> str:  # interpolations such as ${task} in paths give the plain value
        return self.value

    selective = "selective"
    dense = "dense"
    sparse = "sparse"
    weighted = "weighted"


class Filter(str, Enum):
    def __str__(self) -> str:  # interpolations such as ${task} in paths give the plain value
        return self.value

    moe = "moe"
    none = "none"


class CheckpointCheck(str, Enum):
    """What resuming (`task=train ckpt_path=...`) does when the checkpoint's train or val data
    differs from this run's: refuse (`error`) or resume anyway with a warning (`warn`)."""

    def __str__(self) -> str:
        return self.value

    error = "error"
    warn = "warn"


@dataclass
class MFPNetSchema:
    """Fields of `mfp.model.network.MFPNet` set from config (T_h, T_f, K come from the data)."""

    _target_: str = "mfp.model.network.MFPNet"
    hidden: int = 64
    heads: int = 4
    temporal_layers: int = 2
    social_layers: int = 2
    mode_layers: int = 2
    experts: int = 3
    patch_len: int = 4
    patch_stride: int = 2
    filter: Filter = Filter.moe
    trend: bool = True
    temporal_attention: Attention = Attention.selective
    spatial_attention: Attention = Attention.selective
    social_attention: Attention = Attention.dense
    ffn_mult: int = 4
    gate_hidden: int = 16
    dropout: float = 0.1
    in_features: int = 4
    num_agent_types: int = 5
    cv_anchor: bool = True
    cv_window: int = 5


@dataclass
class ConfigSchema:
    """The top level of `conf/config.yaml`; groups are free-form here, typed in their own schemas."""

    data: Any = MISSING
    model: Any = MISSING
    trainer: Any = MISSING
    logger: Any = None
    callbacks: Any = None
    paths: Any = MISSING
    bench: Any = None
    export: Any = None
    task: Task = Task.train
    run_name: str = "mfp"
    seed: int = 42
    ckpt_path: Any = None
    ckpt_check: CheckpointCheck = CheckpointCheck.error
    optimized_metric: Any = None
    tags: list[str] = field(default_factory=lambda: ["default"])
    print_config: bool = True
    plot: Any = None
    eval: Any = None
    runtime: Any = None


def register() -> None:
    """Put the schemas into Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="schema", node=ConfigSchema)
    cs.store(group="model/net", name="mfp_schema", node=MFPNetSchema)


register()
