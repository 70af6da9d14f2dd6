"""The tensor contract between data and model: `Scene` (one sample) and `SceneBatch` (padded).

One scene is one target agent (always index 0) and its neighbours, in the target-centric frame:
origin at the target's last observed position, +x along its heading (see `mfp.data.frames`).
Histories are right-aligned: the last history step is the current time t=0.

| field        | Scene (numpy)       | SceneBatch (torch)   | meaning                                   |
|--------------|---------------------|----------------------|-------------------------------------------|
| hist         | [A, T_h, F] float32 | [B, A, T_h, F]       | x, y, vx, vy per step (F may grow)        |
| hist_mask    | [A, T_h] bool       | [B, A, T_h]          | observed steps                            |
| fut          | [A, T_f, 2] float32 | [B, A, T_f, 2]       | future x, y (None at test time)           |
| fut_mask     | [A, T_f] bool       | [B, A, T_f]          | valid future steps (None at test time)    |
| agent_mask   | (all True)          | [B, A] bool          | real agents, False for padding            |
| agent_type   | [A] int             | [B, A] long          | index into AGENT_TYPES                    |
| origin       | [2] float64         | [B, 2] float64       | global position of the frame origin       |
| heading      | float               | [B] float64          | global heading of the frame's +x axis     |
| scene_id     | str                 | list[str] (len B)    | dataset identifier (file name, token, ...)|
| maneuver     | int (-1 unknown)    | [B] long             | label for per-manoeuvre breakdowns        |

Padded entries are exactly zero in every float field and False in every mask, so a model that
forgets a mask sees zeros, not garbage from another scene.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

AGENT_TYPES: tuple[str, ...] = ("other", "vehicle", "pedestrian", "cyclist", "ego")
"""Agent classes shared by every data source; `agent_type` holds indices into this tuple."""

MANEUVERS: tuple[str, ...] = (
    "straight",
    "left_turn",
    "right_turn",
    "lane_change_left",
    "lane_change_right",
    "stationary",
)
"""Manoeuvre labels for breakdowns; `maneuver` holds indices into this tuple, -1 when unknown."""


class SceneValidationError(ValueError):
    """A scene whose arrays disagree in shape or hold non-finite observed values."""


@dataclass
class Scene:
    """One sample in the target-centric frame, as numpy arrays (see the module docstring)."""

    hist: np.ndarray
    hist_mask: np.ndarray
    agent_type: np.ndarray
    origin: np.ndarray
    heading: float
    scene_id: str
    fut: np.ndarray | None = None
    fut_mask: np.ndarray | None = None
    maneuver: int = -1

    @property
    def num_agents(self) -> int:
        return int(self.hist.shape[0])

    def validate(self, source: str = "") -> Scene:
        """Raise `SceneValidationError` naming the scene and the field when the arrays disagree.

        Checks: shapes consistent across fields, at least one agent, the target observed at the
        current step, finite values wherever a mask says the step is observed, finite frame.
        Returns the scene itself so calls can be chained.
        """
        where = f"scene {self.scene_id!r}" + (f" from {source}" if source else "")

        def fail(field: str, problem: str, fix: str) -> None:
            raise SceneValidationError(f"{where}: field '{field}' {problem}. {fix}")

        if self.hist.ndim != 3:
            fail("hist", f"has shape {self.hist.shape}, expected [A, T_h, F]", "Check the reader.")
        a, t_h, f = self.hist.shape
        if a < 1:
            fail("hist", "has no agents", "Every scene needs its target agent at index 0.")
        if f < 2:
            fail("hist", f"has {f} features, expected at least x and y", "Check the reader.")
        if self.hist_mask.shape != (a, t_h):
            fail("hist_mask", f"has shape {self.hist_mask.shape}, expected {(a, t_h)}",
                 "It must have one entry per agent and history step.")
        if self.agent_type.shape != (a,):
            fail("agent_type", f"has shape {self.agent_type.shape}, expected {(a,)}",
                 "It must have one entry per agent.")
        if np.any(self.agent_type < 0) or np.any(self.agent_type >= len(AGENT_TYPES)):
            fail("agent_type", f"holds values outside 0..{len(AGENT_TYPES) - 1}",
                 f"Map classes onto mfp.data.batch.AGENT_TYPES {AGENT_TYPES}.")
        if not self.hist_mask[0, -1]:
            fail("hist_mask", "says the target (agent 0) is not observed at the current step",
                 "Histories are right-aligned: the target must be observed at t=0.")
        bad = ~np.isfinite(self.hist).all(axis=-1) & self.hist_mask
        if bad.any():
            ag, st = np.argwhere(bad)[0]
            fail("hist", f"holds NaN/inf at observed step {st} of agent {ag} "
                 f"({int(bad.sum())} such steps)", "Drop those steps or mark them unobserved.")
        if np.asarray(self.origin).shape != (2,) or not np.isfinite(self.origin).all():
            fail("origin", f"is {self.origin!r}, expected two finite numbers", "Check the frame.")
        if not np.isfinite(self.heading):
            fail("heading", f"is {self.heading!r}", "Check the frame.")
        if (self.fut is None) != (self.fut_mask is None):
            fail("fut", "and fut_mask must both be given or both be None", "Check the reader.")
        if self.fut is not None:
            t_f = self.fut.shape[1] if self.fut.ndim == 3 else -1
            if self.fut.ndim != 3 or self.fut.shape[0] != a or self.fut.shape[2] != 2:
                fail("fut", f"has shape {self.fut.shape}, expected [{a}, T_f, 2]", "Check the reader.")
            if self.fut_mask.shape != (a, t_f):
                fail("fut_mask", f"has shape {self.fut_mask.shape}, expected {(a, t_f)}",
                     "It must have one entry per agent and future step.")
            badf = ~np.isfinite(self.fut).all(axis=-1) & self.fut_mask
            if badf.any():
                ag, st = np.argwhere(badf)[0]
                fail("fut", f"holds NaN/inf at valid future step {st} of agent {ag}",
                     "Drop those steps or mark them invalid.")
        return self


@dataclass
class SceneBatch:
    """A padded batch of scenes (see the module docstring for every field's shape)."""

    hist: torch.Tensor
    hist_mask: torch.Tensor
    agent_mask: torch.Tensor
    agent_type: torch.Tensor
    origin: torch.Tensor
    heading: torch.Tensor
    scene_id: list[str]
    maneuver: torch.Tensor
    fut: torch.Tensor | None = None
    fut_mask: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.hist.shape[0])

    @property
    def num_agents(self) -> int:
        """A, the padded number of agents."""
        return int(self.hist.shape[1])

    @property
    def has_future(self) -> bool:
        return self.fut is not None

    def __len__(self) -> int:
        return self.batch_size

    def to(self, device: torch.device | str, non_blocking: bool = False) -> SceneBatch:
        """Move every tensor to `device` (origin and heading keep float64)."""
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                value = value.to(device, non_blocking=non_blocking)
            moved[f.name] = value
        return SceneBatch(**moved)

    def pin_memory(self) -> SceneBatch:
        """Called by DataLoader(pin_memory=True)."""
        pinned = {}
        for f in fields(self):
            value = getattr(self, f.name)
            pinned[f.name] = value.pin_memory() if isinstance(value, torch.Tensor) else value
        return SceneBatch(**pinned)

    def replace(self, **changes) -> SceneBatch:
        return replace(self, **changes)

    def index_select(self, index: torch.Tensor | Sequence[int]) -> SceneBatch:
        """The sub-batch of the given scene indices (agent padding is kept)."""
        index = torch.as_tensor(index, dtype=torch.long)
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                value = value.index_select(0, index.to(value.device))
            elif isinstance(value, list):
                value = [value[i] for i in index.tolist()]
            out[f.name] = value
        return SceneBatch(**out)

    def validate(self) -> SceneBatch:
        """Raise `SceneValidationError` when shapes disagree, masks are inconsistent or observed
        values are non-finite; names the offending scene id."""
        b, a, t_h, _ = self.hist.shape

        def fail(field: str, problem: str, row: int | None = None) -> None:
            sid = f" (scene {self.scene_id[row]!r})" if row is not None else ""
            raise SceneValidationError(f"SceneBatch field '{field}'{sid} {problem}.")

        expect = {
            "hist_mask": (b, a, t_h),
            "agent_mask": (b, a),
            "agent_type": (b, a),
            "origin": (b, 2),
            "heading": (b,),
            "maneuver": (b,),
        }
        for name, shape in expect.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                fail(name, f"has shape {got}, expected {shape}")
        if len(self.scene_id) != b:
            fail("scene_id", f"has {len(self.scene_id)} entries, expected {b}")
        if (self.hist_mask & ~self.agent_mask[..., None]).any():
            row = int((self.hist_mask & ~self.agent_mask[..., None]).flatten(1).any(1).nonzero()[0])
            fail("hist_mask", "marks steps of a padding agent as observed", row)
        if not bool(self.hist_mask[:, 0, -1].all()):
            fail("hist_mask", "says a target is unobserved at the current step",
                 int((~self.hist_mask[:, 0, -1]).nonzero()[0]))
        bad = ~torch.isfinite(self.hist).all(-1) & self.hist_mask
        if bad.any():
            fail("hist", "holds NaN/inf at observed steps", int(bad.flatten(1).any(1).nonzero()[0]))
        if self.fut is not None:
            t_f = self.fut.shape[2]
            if tuple(self.fut.shape) != (b, a, t_f, 2):
                fail("fut", f"has shape {tuple(self.fut.shape)}, expected {(b, a, t_f, 2)}")
            if self.fut_mask is None or tuple(self.fut_mask.shape) != (b, a, t_f):
                fail("fut_mask", f"must have shape {(b, a, t_f)}")
            badf = ~torch.isfinite(self.fut).all(-1) & self.fut_mask
            if badf.any():
                fail("fut", "holds NaN/inf at valid steps", int(badf.flatten(1).any(1).nonzero()[0]))
        return self


def collate_scenes(scenes: Sequence[Scene] | SceneBatch) -> SceneBatch:
    """Pad a list of scenes to the largest agent count in it and build the masks.

    A `SceneBatch` passes through unchanged, so this is also the collate for datasets that
    already return whole batches (`CachedScenes.__getitems__`). All scenes must share T_h, F and
    T_f; either all carry futures or none does.
    """
    if isinstance(scenes, SceneBatch):
        return scenes
    if len(scenes) == 0:
        raise ValueError("collate_scenes got an empty list of scenes")
    first = scenes[0]
    _, t_h, f = first.hist.shape
    with_future = first.fut is not None
    t_f = first.fut.shape[1] if with_future else 0
    for s in scenes:
        if s.hist.shape[1:] != (t_h, f):
            raise SceneValidationError(
                f"scene {s.scene_id!r}: hist has shape {s.hist.shape}, but scene "
                f"{first.scene_id!r} in the same batch has [A, {t_h}, {f}]; every scene of a data "
                "set must use the same history length and features."
            )
        if (s.fut is not None) != with_future or (with_future and s.fut.shape[1] != t_f):
            raise SceneValidationError(
                f"scene {s.scene_id!r}: its future ({None if s.fut is None else s.fut.shape}) "
                f"disagrees with scene {first.scene_id!r}'s in the same batch."
            )
    b = len(scenes)
    a = max(s.num_agents for s in scenes)
    hist = np.zeros((b, a, t_h, f), np.float32)
    hist_mask = np.zeros((b, a, t_h), bool)
    agent_mask = np.zeros((b, a), bool)
    agent_type = np.zeros((b, a), np.int64)
    fut = np.zeros((b, a, t_f, 2), np.float32) if with_future else None
    fut_mask = np.zeros((b, a, t_f), bool) if with_future else None
    for i, s in enumerate(scenes):
        n = s.num_agents
        m = s.hist_mask.astype(bool)
        # Zero unobserved steps so padding never carries stale values from the source.
        hist[i, :n] = np.where(m[..., None], s.hist, 0.0)
        hist_mask[i, :n] = m
        agent_mask[i, :n] = True
        agent_type[i, :n] = s.agent_type
        if with_future:
            fm = s.fut_mask.astype(bool)
            fut[i, :n] = np.where(fm[..., None], s.fut, 0.0)
            fut_mask[i, :n] = fm
    return SceneBatch(
        hist=torch.from_numpy(hist),
        hist_mask=torch.from_numpy(hist_mask),
        agent_mask=torch.from_numpy(agent_mask),
        agent_type=torch.from_numpy(agent_type),
        origin=torch.from_numpy(np.stack([np.asarray(s.origin, np.float64) for s in scenes])),
        heading=torch.tensor([float(s.heading) for s in scenes], dtype=torch.float64),
        scene_id=[str(s.scene_id) for s in scenes],
        maneuver=torch.tensor([int(s.maneuver) for s in scenes], dtype=torch.long),
        fut=None if fut is None else torch.from_numpy(fut),
        fut_mask=None if fut_mask is None else torch.from_numpy(fut_mask),
    )
