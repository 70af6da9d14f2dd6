"""`mfp.Predictor`: a trained checkpoint -> K trajectories in the global frame, no Hydra needed.

    from mfp import Predictor
    predictor = Predictor.from_checkpoint("logs/train/runs/<run>/checkpoints/epoch_007.ckpt")
    pred = predictor.predict(positions, valid)   # positions [A, T, 2] global, target at row 0
    pred.traj, pred.probs                         # [K, T_f, 2] global frame, [K] summing to 1

The checkpoint carries the composed config of its training run; the predictor rebuilds the
network from it (`mfp.build.build_net`, the builder every task uses) and takes the input rules
from the data source that config names: the time grid (dt, T_h), the neighbour selection
(observed at the current step, within `radius`, nearest first, at most `max_neighbors`) and the
heading rule. Tracks then go through the same code as the data sets' readers
(`mfp.data.tracks.scenes_from_tracks`: target-centric frame, finite-difference velocities) and
the same collate as training, so a scene predicted here gives exactly what `task=predict`
writes for it.

Input conventions: positions on the data set's regular time grid, right-aligned (the last step
is the current time); steps before it that a track was not observed at are False in `valid`
(their positions are ignored, NaN allowed there). With more than T_h steps the last T_h are
used. Observed positions must be finite, and the target must be observed at the current step.

Backends: the network's forward is the only part that changes. `backend="eager"` (default) runs
the PyTorch module, on CPU in fp32 as one call of mfp's C kernels (`mfp.model.native`);
`backend="aoti"` runs an AOTInductor package of it (`mfp.export`, CPU only; by default calling
the same kernels, level with eager in speed, experiments/RESULTS.md's Table 3):
the prebuilt file `package=` (e.g. task=export's model.aoti.pt2), or one compiled on first use
into `cache_dir` (default ~/.cache/mfp/aoti), named by the checkpoint's content hash, the torch
version and the thread count, so a changed checkpoint never reuses a stale package. Either way
the package is checked against the eager network on a probe batch before it is used, within
`AOTI_ATOL` (the export tolerance).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mfp.build import build_datamodule, build_net
from mfp.checkpoints import load_checkpoint, load_weights, saved_config
from mfp.data.batch import AGENT_TYPES, Scene, collate_scenes
from mfp.data.frames import to_global_frame_batch
from mfp.data.sources._inputs import select_neighbours
from mfp.data.tracks import scenes_from_tracks
from mfp.export import AotiPackageError, AotiRunner, aoti_options, export_aoti, max_abs_diff

log = logging.getLogger(__name__)
BACKENDS = ("eager", "aoti")
AOTI_ATOL = 1e-4  # conf/config.yaml export.atol: what every exported file must reproduce


class PredictorInputError(ValueError):
    """Tracks handed to `Predictor.predict` that the network cannot read (the message says why)."""


@dataclass
class Prediction:
    """The target's K predicted futures in the global frame, most probable first is NOT implied:
    modes are in the network's order, `probs` says which is most likely."""

    scene_id: str
    traj: np.ndarray    # [K, T_f, 2] float64, global frame
    probs: np.ndarray   # [K] float32, sums to 1


@dataclass
class InputRules:
    """How raw tracks become the network's input (taken from the training data's source)."""

    t_hist: int
    t_fut: int
    dt: float
    radius: float | None = None          # neighbours within this distance at the current step
    max_neighbors: int | None = None     # ... nearest first, at most this many
    heading_min_dist: float = 0.5        # heading from the target's motion over >= this (m)
    default_agent_type: str = "vehicle"


class Predictor:
    """Runs a trained network on raw global-frame tracks (see the module docstring).

    Args:
        net: the network (`forward(SceneBatch) -> {"traj", "logits", ...}`), weights loaded.
        rules: the input rules of the data the network was trained on.
        device: where the network runs ("cpu", "cuda", ...).
        batch_size: scenes per forward in `predict_many`.
        forward: what runs the network on a `SceneBatch` (default: `net` itself; e.g. an
            `mfp.export.AotiRunner` of it, see `use_aoti`).
    """

    def __init__(self, net: nn.Module, rules: InputRules, device: str | torch.device = "cpu",
                 batch_size: int = 64, forward=None):
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.rules = rules
        self.batch_size = int(batch_size)
        self.forward = forward if forward is not None else self.net
        self.backend = "eager" if forward is None else type(forward).__name__

    # ----------------------------------------------------------------------------- loading
    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str | torch.device = "cpu",
                        batch_size: int = 64, backend: str = "eager",
                        package: str | os.PathLike | None = None,
                        cache_dir: str | os.PathLike | None = None) -> Predictor:
        """The network of a Lightning checkpoint written by `mfp.run`, built from the config
        stored in it; the data set itself is not needed (nothing is read from `data.root`).
        `backend`, `package`, `cache_dir`: how its forward runs (module docstring)."""
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}: use one of {', '.join(BACKENDS)}")
        if package is not None and backend != "aoti":
            raise ValueError("package= is an AOTInductor package: pass backend='aoti' with it")
        ckpt = load_checkpoint(path)
        cfg = saved_config(ckpt, path, fix="; otherwise build the network yourself and use "
                                           "Predictor(net, InputRules(...))")
        datamodule = build_datamodule(cfg)  # lazy: nothing is read or built
        net = build_net(cfg, datamodule)
        load_weights(net, path, ckpt=ckpt)
        predictor = cls(net, rules_of(datamodule.source), device=device, batch_size=batch_size)
        if backend == "aoti":
            predictor.use_aoti(package if package is not None else
                               cached_package(path, cache_dir), compile_missing=package is None)
        return predictor

    def use_aoti(self, package: str | os.PathLike, compile_missing: bool = False) -> None:
        """Run the network's forward from the AOTInductor package at `package`. With
        `compile_missing` (a cache entry), a missing or unloadable file is compiled from the
        network first; otherwise it is an AotiPackageError. Refused unless the package
        reproduces the eager network on a probe batch."""
        if self.device.type != "cpu":
            raise ValueError(f"backend='aoti' runs on the cpu; this predictor is on {self.device}")
        probe = collate_scenes(self.probe_scenes())
        runner = None
        if not compile_missing or Path(package).exists():
            try:
                runner = AotiRunner(package)
            except AotiPackageError as err:
                if not compile_missing:
                    raise
                log.warning("rebuilding a damaged cached AOTInductor package: %s", err)
        if runner is None:
            # conf/config.yaml's export.aoti defaults: the package task=export writes
            options = aoti_options(freezing=False, max_autotune=False, threads=None)
            runner = AotiRunner(export_aoti(self.net, probe, package, options))
        with torch.inference_mode():
            diff = max(max_abs_diff(runner(probe), self.net(probe)).values())
        if not diff <= AOTI_ATOL:
            raise AotiPackageError(f"{package} does not reproduce this network (max |diff| "
                                   f"{diff:.2e} > {AOTI_ATOL}): it was compiled from another "
                                   "checkpoint; pass that checkpoint's package, or none")
        self.forward, self.backend = runner, "aoti"

    def probe_scenes(self) -> list[Scene]:
        """Two small scenes of straight tracks, through the same rules as real ones."""
        t = self.rules.t_hist
        steps = np.arange(t, dtype=np.float64)[None, :, None]
        xy = np.concatenate([steps * [1.0, 0.2], steps * [0.8, -0.1] + [4.0, 3.0],
                             steps * [-0.5, 0.5] + [-6.0, 1.0]])
        return [self.scene(xy, scene_id="probe-0"), self.scene(xy[:2], scene_id="probe-1")]

    # ----------------------------------------------------------------------------- inference
    def predict(self, positions, valid=None, agent_type=None, target: int = 0,
                scene_id: str = "scene", heading: float | None = None) -> Prediction:
        """The target's K futures for one scene.

        Args:
            positions: [A, T, 2] global positions of every agent, T >= T_h, right-aligned.
            valid: [A, T] bool, observed steps (default: where positions are finite).
            agent_type: [A] indices into `mfp.data.batch.AGENT_TYPES` or their names
                (default: the training data's target class for every agent).
            target: row of the agent to predict.
            scene_id: carried into the result.
            heading: the target's heading (radians, global frame) where the data set takes it
                from annotations (nuScenes); default: estimated from its motion, as in training.
        """
        return self.predict_many([dict(positions=positions, valid=valid, agent_type=agent_type,
                                       target=target, scene_id=scene_id, heading=heading)])[0]

    def predict_many(self, scenes: Sequence[dict]) -> list[Prediction]:
        """`predict` for several scenes (each a dict of its keyword arguments), batched."""
        cut = [self.scene(**s) for s in scenes]
        return self.predict_scenes(cut)

    def predict_scenes(self, scenes: Sequence[Scene]) -> list[Prediction]:
        """Predictions for scenes already in the target-centric frame (e.g. from a cache)."""
        out: list[Prediction] = []
        for start in range(0, len(scenes), self.batch_size):
            batch = collate_scenes(list(scenes[start:start + self.batch_size]))
            with torch.inference_mode():
                pred = self.forward(batch.to(self.device))
            traj = to_global_frame_batch(pred["traj"].cpu(), batch.origin, batch.heading)
            probs = pred["logits"].float().softmax(-1).cpu()
            out.extend(Prediction(sid, traj[i].numpy(), probs[i].numpy())
                       for i, sid in enumerate(batch.scene_id))
        return out

    def scene(self, positions, valid=None, agent_type=None, target: int = 0,
              scene_id: str = "scene", heading: float | None = None) -> Scene:
        """Raw tracks -> the target-centric `Scene` the network reads (checks included)."""
        r = self.rules
        xy, ok, types = check_tracks(positions, valid, agent_type, target, r.t_hist,
                                     r.default_agent_type, scene_id)
        nb = select_neighbours(xy[:, -1], ok[:, -1], target, r.radius, r.max_neighbors)
        order = np.concatenate([[target], nb]).astype(np.int64)
        min_dist, fallback = r.heading_min_dist, 0.0
        if heading is None and math.isinf(min_dist):
            raise PredictorInputError(
                f"scene {scene_id!r}: the network's training data takes the target's heading from "
                "annotations (the box yaw), not from its motion: pass heading=<yaw in radians>")
        if heading is not None:
            if not math.isfinite(float(heading)):
                raise PredictorInputError(f"scene {scene_id!r}: heading={heading} is not finite")
            min_dist, fallback = math.inf, float(heading)
        return scenes_from_tracks(
            xy[order][None], ok[order][None], np.array([len(order)]), types[order][None],
            t_hist=r.t_hist, dt=r.dt, scene_ids=[str(scene_id)], has_future=False,
            heading_min_dist=min_dist, heading_fallback=fallback,
        )[0]


def cached_package(checkpoint: str | os.PathLike, cache_dir: str | os.PathLike | None) -> Path:
    """Where the AOTInductor package of `checkpoint` is cached: named by the checkpoint's bytes,
    the torch version and the thread count compiled into the kernels."""
    digest = hashlib.sha256()
    with open(checkpoint, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    root = Path(cache_dir) if cache_dir is not None else (
        Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mfp" / "aoti")
    key = f"{digest.hexdigest()[:20]}-torch{torch.__version__}-t{torch.get_num_threads()}"
    return root / f"{key}.aoti.pt2"


def rules_of(source) -> InputRules:
    """The input rules of a data source (its timing, neighbour selection and heading rule)."""
    tm = source.timing
    return InputRules(t_hist=int(tm.t_hist), t_fut=int(tm.t_fut), dt=float(tm.dt),
                      radius=source.radius, max_neighbors=source.max_neighbors,
                      heading_min_dist=float(source.heading_min_dist),
                      default_agent_type=source.target_type)


def _agent_types(agent_type, n: int, default: str, where: str) -> np.ndarray:
    if agent_type is None:
        return np.full(n, AGENT_TYPES.index(default), np.int8)
    values = list(np.asarray(agent_type).reshape(-1)) if not isinstance(agent_type, str) else [agent_type]
    if len(values) != n:
        raise PredictorInputError(f"{where}: agent_type has {len(values)} entries for {n} agents")
    out = np.empty(n, np.int8)
    for i, v in enumerate(values):
        if isinstance(v, (str, np.str_)):
            if str(v) not in AGENT_TYPES:
                raise PredictorInputError(f"{where}: agent_type[{i}]={v!r} is not one of "
                                          f"{list(AGENT_TYPES)}")
            out[i] = AGENT_TYPES.index(str(v))
        else:
            if not 0 <= int(v) < len(AGENT_TYPES):
                raise PredictorInputError(f"{where}: agent_type[{i}]={v} is not an index into "
                                          f"{list(AGENT_TYPES)}")
            out[i] = int(v)
    return out


def check_tracks(positions, valid, agent_type, target: int, t_hist: int, default_type: str,
                 scene_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated `(xy [A, T_h, 2] float64, valid [A, T_h] bool, types [A] int8)` of raw tracks;
    anything the network cannot read raises PredictorInputError saying what and how to fix it."""
    where = f"scene {scene_id!r}"
    xy = np.asarray(positions, np.float64)
    if xy.ndim != 3 or xy.shape[-1] != 2 or xy.shape[0] < 1:
        raise PredictorInputError(f"{where}: positions have shape {xy.shape}; expected "
                                  "[A, T, 2] (agents, time steps, x/y) with at least one agent")
    a, t = xy.shape[:2]
    if t < t_hist:
        raise PredictorInputError(f"{where}: positions have {t} time steps, fewer than the {t_hist} "
                                  "observed steps the network reads; pad the start with steps "
                                  "marked unobserved in `valid`")
    ok = np.isfinite(xy).all(-1) if valid is None else np.asarray(valid)
    if ok.shape != (a, t):
        raise PredictorInputError(f"{where}: valid has shape {ok.shape}; expected {(a, t)} "
                                  "(one flag per agent and step of positions)")
    ok = ok.astype(bool)
    if not 0 <= int(target) < a:
        raise PredictorInputError(f"{where}: target={target} is not an agent row (0..{a - 1})")
    xy, ok = xy[:, t - t_hist:], ok[:, t - t_hist:]
    bad = ok & ~np.isfinite(xy).all(-1)
    if bad.any():
        i, s = map(int, np.argwhere(bad)[0])
        raise PredictorInputError(f"{where}: agent {i} has a non-finite position at observed step "
                                  f"{s} of the last {t_hist}; mark the step unobserved in `valid` "
                                  "or fix the value")
    if not ok[int(target), -1]:
        raise PredictorInputError(f"{where}: the target (row {target}) is not observed at the "
                                  "current (last) step; predictions start from its current position")
    xy = np.where(ok[..., None], xy, 0.0)
    return xy, ok, _agent_types(agent_type, a, default_type, where)
