"""Structured-config schemas and range checks: a mistyped key or a bad value fails at start.

The schemas are registered in Hydra's ConfigStore and used from the YAML tree's defaults lists
(`conf/config.yaml` uses `schema`, `conf/model/mfp.yaml` uses `net/mfp_schema`). They type the
fields and hold no values: every default lives once, in `conf/` (a field the YAML tree leaves
unset fails as `Missing mandatory value`). With them, `model.net.hiden=32` fails with Hydra's
"Key 'hiden' not in ..." and `model.net.temporal_attention=fancy` with "Invalid value 'fancy',
expected one of [...]", both naming the key, before any data is touched.

Types do not bound numbers, so `validate(cfg)` checks the numeric ranges a run needs (RANGES)
and a few relations between keys: `trainer.max_epochs=-1` (Lightning's "forever", which the
learning-rate schedule cannot stretch over) or `data.batch_size=0` fail at start with a
`ConfigError` that names the key, the value and what it must be, not deep in the first epoch.

`mfp.model.network.MFPNet` keeps keyword defaults of its own: they are the paper's network at
Argoverse timing, so the model package stays usable without Hydra (mfp.model imports no config).
`conf/model/mfp.yaml` sets every one of them explicitly and a test keeps the two equal.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf


class ConfigError(ValueError):
    """A config value a run cannot use; the message names the key, the value and the fix."""


class _PlainEnum(str, Enum):
    def __str__(self) -> str:  # interpolations such as ${task} in paths give the plain value
        return self.value


class Task(_PlainEnum):
    train = "train"
    eval = "eval"
    predict = "predict"
    plot = "plot"
    bench = "bench"
    export = "export"


class Attention(_PlainEnum):
    selective = "selective"
    dense = "dense"
    sparse = "sparse"
    weighted = "weighted"


class Filter(_PlainEnum):
    moe = "moe"
    none = "none"


class CheckpointCheck(_PlainEnum):
    """What resuming (`task=train ckpt_path=...`) does when the checkpoint's train or val data
    differs from this run's: refuse (`error`) or resume anyway with a warning (`warn`)."""

    error = "error"
    warn = "warn"


@dataclass
class MFPNetSchema:
    """Fields of `mfp.model.network.MFPNet` set from config (T_h, T_f, K come from the data)."""

    _target_: str = "mfp.model.network.MFPNet"
    hidden: int = MISSING
    heads: int = MISSING
    temporal_layers: int = MISSING
    social_layers: int = MISSING
    mode_layers: int = MISSING
    experts: int = MISSING
    patch_len: int = MISSING
    patch_stride: int = MISSING
    filter: Filter = MISSING
    trend: bool = MISSING
    temporal_attention: Attention = MISSING
    spatial_attention: Attention = MISSING
    social_attention: Attention = MISSING
    ffn_mult: int = MISSING
    gate_hidden: int = MISSING
    dropout: float = MISSING
    in_features: int = MISSING
    num_agent_types: int = MISSING
    cv_anchor: bool = MISSING
    cv_window: int = MISSING
    input_scale: list[float] | None = None  # divisors of the history features (null: none)
    offset_speed_floor: float | None = None  # offsets scaled by anchor speed + this (m/s; null: off)
    shared_offset: bool = False  # one scene-dependent offset added to every mode (not in the paper)
    chunk_rows: int | None = 1280  # agent encoders in chunks of at most B x A rows (null: one pass)


@dataclass
class ConfigSchema:
    """The top level of `conf/config.yaml`; groups are free-form here (typed in their own
    schemas where they have one). `None` marks the optional groups and sections."""

    data: Any = MISSING
    model: Any = MISSING
    trainer: Any = MISSING
    paths: Any = MISSING
    logger: Any = None
    callbacks: Any = None
    bench: Any = None
    export: Any = None
    plot: Any = None
    eval: Any = None
    runtime: Any = None
    task: Task = MISSING
    run_name: str = MISSING
    seed: int = MISSING
    ckpt_path: Any = MISSING
    ckpt_check: CheckpointCheck = MISSING
    optimized_metric: Any = MISSING
    tags: list[str] = MISSING
    print_config: bool = MISSING


def register() -> None:
    """Put the schemas into Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="schema", node=ConfigSchema)
    cs.store(group="model/net", name="mfp_schema", node=MFPNetSchema)


# ----------------------------------------------------------------------------- numeric ranges
@dataclass(frozen=True)
class Range:
    """`low <= value <= high` (`low < value` / `value < high` where open); ints where
    `integer`; null allowed where `nullable` (the key's "off" or "derive it" value)."""

    low: float | None = None
    high: float | None = None
    integer: bool = True
    nullable: bool = False
    low_open: bool = False
    high_open: bool = False
    why: str = ""

    def requirement(self) -> str:
        kind = "an integer" if self.integer else "a number"
        bounds = []
        if self.low is not None:
            bounds.append(f"{'>' if self.low_open else '>='} {_number(self.low)}")
        if self.high is not None:
            bounds.append(f"{'<' if self.high_open else '<='} {_number(self.high)}")
        text = f"{kind} {' and '.join(bounds)}".strip()
        return text + (" (or null)" if self.nullable else "") + (f"; {self.why}" if self.why else "")

    def accepts(self, value: Any) -> bool:
        if value is None:
            return self.nullable
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.integer and not float(value).is_integer():
            return False
        if not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def _count(low: int = 1, **kw) -> Range:
    return Range(low=low, **kw)


def _fraction(**kw) -> Range:
    return Range(low=0.0, high=1.0, integer=False, **kw)


RANGES: dict[str, Range] = {
    "seed": Range(low=0, high=2**32 - 1, why="numpy and Lightning seeds are 32-bit"),
    "data.batch_size": _count(),
    "data.eval_batch_size": _count(nullable=True),
    "data.num_workers": _count(0),
    "data.preprocess_workers": _count(0, nullable=True),
    "data.num_modes": _count(nullable=True),
    "data.augment_mirror": _fraction(why="the probability of mirroring a training scene"),
    "data.extra_targets.min_hist": _count(nullable=True),
    "data.extra_targets.max_per_scene": _count(nullable=True),
    "trainer.max_epochs": _count(why="the learning-rate schedule needs a finite length, so "
                                     "Lightning's -1 (train forever) is not supported"),
    "trainer.min_epochs": _count(0, nullable=True),
    "trainer.check_val_every_n_epoch": _count(nullable=True),
    "trainer.log_every_n_steps": _count(),
    "trainer.accumulate_grad_batches": _count(),
    "trainer.gradient_clip_val": Range(low=0.0, integer=False, nullable=True),
    "model.lr": Range(low=0.0, low_open=True, integer=False),
    "model.weight_decay": Range(low=0.0, integer=False),
    "model.warmup_ratio": _fraction(high_open=True),
    "model.warmup_steps": _count(0, nullable=True),
    "model.min_lr_ratio": _fraction(),
    "model.net.hidden": _count(),
    "model.net.heads": _count(),
    "model.net.temporal_layers": _count(),
    "model.net.social_layers": _count(0),
    "model.net.mode_layers": _count(0),
    "model.net.experts": _count(),
    "model.net.patch_len": _count(),
    "model.net.patch_stride": _count(),
    "model.net.ffn_mult": _count(),
    "model.net.gate_hidden": _count(),
    "model.net.dropout": _fraction(high_open=True),
    "model.net.in_features": _count(2, why="x, y (then vx, vy) per step"),
    "model.net.num_agent_types": _count(),
    "model.net.cv_window": _count(),
    "model.net.chunk_rows": _count(nullable=True),
    "model.net.offset_speed_floor": Range(low=0.0, low_open=True, integer=False, nullable=True),
    "model.net.window": _count(),
    "model.net.spread": Range(low=0.0, high=1.0, integer=False, high_open=True),
    "model.loss.alpha": Range(low=0.0, integer=False),
    "model.loss.beta": Range(low=0.0, integer=False),
    "model.loss.gamma": Range(low=0.0, integer=False),
    "model.loss.label_smoothing": _fraction(high_open=True),
    "model.loss.wta_relax": _fraction(high_open=True),
    "model.loss.ewta_fraction": _fraction(),
    "model.loss.patch_len": _count(nullable=True),
    "model.loss.patch_stride": _count(nullable=True),
    "eval.corruption.outlier_rate": _fraction(),
    "eval.corruption.noise_std": Range(low=0.0, integer=False),
    "plot.num_scenes": _count(),
    "plot.cols": _count(),
}

_ABSENT = object()


def _value(cfg: DictConfig, key: str) -> Any:
    node = OmegaConf.select(cfg, key, default=_ABSENT, throw_on_missing=False)
    return node.value if isinstance(node, Enum) else node


def _problems(cfg: DictConfig) -> list[str]:
    problems = []
    for key, rng in RANGES.items():
        value = _value(cfg, key)
        if value is _ABSENT or isinstance(value, (Mapping, DictConfig)):
            continue
        if not rng.accepts(value):
            problems.append(f"{key}={value!r} must be {rng.requirement()}")
    ks = _value(cfg, "data.ks")
    if ks is not _ABSENT and ks is not None:
        ks = list(ks)
        if not ks or not all(Range(low=1).accepts(k) for k in ks):
            problems.append(f"data.ks={ks} must be a non-empty list of integers >= 1")
        else:
            modes = _value(cfg, "data.num_modes")
            if isinstance(modes, int) and modes >= 1 and modes < max(ks):
                problems.append(f"data.num_modes={modes} is smaller than the largest reported K "
                                f"{max(ks)}: raise data.num_modes or lower data.ks")
    hidden, heads = _value(cfg, "model.net.hidden"), _value(cfg, "model.net.heads")
    if isinstance(hidden, int) and isinstance(heads, int) and hidden >= 1 and heads >= 1 \
            and hidden % heads:
        problems.append(f"model.net.hidden={hidden} must be divisible by model.net.heads={heads} "
                        "(each attention head takes an equal share of the width)")
    lo, hi = _value(cfg, "trainer.min_epochs"), _value(cfg, "trainer.max_epochs")
    if isinstance(lo, int) and isinstance(hi, int) and hi >= 1 and lo > hi:
        problems.append(f"trainer.min_epochs={lo} exceeds trainer.max_epochs={hi}")
    return problems


def validate(cfg: DictConfig) -> None:
    """Raise ConfigError listing every value of RANGES (and related keys) a run cannot use."""
    problems = _problems(cfg)
    if problems:
        lines = "\n  ".join(problems)
        raise ConfigError(f"invalid config value{'s' if len(problems) > 1 else ''}:\n  {lines}\n"
                          "Fix the override (or the YAML file in conf/ that sets it).")


register()
