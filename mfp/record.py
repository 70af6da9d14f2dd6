"""RunRecord: the typed schema of a run directory's `metrics.json`.

`mfp.run` writes one record per job (also when the task raises: `status: failed` and the
`error`), and `experiments/` reads it back through the same class, so the writer and the reader
cannot drift apart. Every key is documented on its field; fields that a task does not produce
stay `None` (or empty) and are left out of the file.

Files written before the schema had a version (`version` absent) read as version 0: their keys
are the same, so they load unchanged; keys this version does not know are kept in `extra`
rather than dropped, and written back as they were.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

VERSION = 1
STATUSES = ("running", "ok", "failed", "diverged")


@dataclass
class DataInfo:
    """What the run's data was: enough to group runs into table rows without the config."""

    source: str | None = None        # the source's name: synthetic, argoverse, av2, nuscenes, ethucy
    convention: str | None = None    # metric convention: argoverse | nuscenes | ethucy
    ks: list[int] = field(default_factory=list)  # the K of minADE_K / minFDE_K / MR_K
    timing: dict | None = None       # {dt, t_hist, t_fut} in seconds / steps

    @classmethod
    def from_dict(cls, d: Any) -> DataInfo:
        d = d if isinstance(d, dict) else {}
        ks = d.get("ks")
        timing = d.get("timing")
        return cls(source=d.get("source"), convention=d.get("convention"),
                   ks=[int(k) for k in ks] if isinstance(ks, list) else [],
                   timing=timing if isinstance(timing, dict) else None)


@dataclass
class RunRecord:
    """One job's results; `metrics.json` is `RunRecord.to_dict()` as JSON."""

    task: str                                   # train | eval | predict | plot | bench | export
    run_name: str = "mfp"
    seed: int | None = None
    tags: list[str] = field(default_factory=list)
    status: str = "running"                     # one of STATUSES
    error: str | None = None                    # `Type: message` when status is failed/diverged
    version: int = VERSION
    wall_time_s: float | None = None            # the whole task, set-up included
    git_revision: str | None = None             # `<sha>` or `<sha>-dirty`
    parameters: int | None = None               # of the network
    trainable_parameters: int | None = None
    # experts the MoE frequency filter really uses: the configured count clamped to the non-DC
    # frequency bins of T_h (nuScenes' T_h = 5: at most 2); None without that filter
    filter_experts: int | None = None
    data: DataInfo = field(default_factory=DataInfo)
    cache_keys: dict[str, str] = field(default_factory=dict)   # {split: cache key}
    val: dict[str, float] = field(default_factory=dict)        # {"val/minFDE_6": ...}
    test: dict[str, float] = field(default_factory=dict)       # {"test/minFDE_6": ...}
    # train
    fit_time_s: float | None = None
    epochs: int | None = None                   # epochs completed
    best_checkpoint: str | None = None
    skipped_nonfinite_steps: int | None = None
    # eval / predict / plot / bench / export: the weights used
    checkpoint: str | None = None
    corruption: dict | None = None              # eval.corruption, when active
    # predict
    num_predictions: int | None = None
    predictions: str | None = None              # predictions.npz
    submission: str | None = None               # the data set's submission file, where one exists
    # what the submission lacks: {"count": N, "ids": [scenes not predicted],
    # "skipped_inputs": [{"file", "reason"} of inputs left out while reading]}
    missing_predictions: dict | None = None
    # plot / train
    plots: list[str] = field(default_factory=list)
    learning_curves: str | None = None
    # bench / export: the report each writes beside this file
    report: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # keys of other versions, kept as read

    def to_dict(self) -> dict:
        """The JSON object of metrics.json: unset fields left out, `extra` merged back."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "extra":
                continue
            value = getattr(self, f.name)
            if value is None or (isinstance(value, (list, dict)) and not value
                                 and f.name not in ("val", "tags")):
                continue
            out[f.name] = dataclasses.asdict(value) if isinstance(value, DataInfo) else value
        return {**self.extra, **out}

    def write(self, path: str | os.PathLike) -> Path:
        """Write atomically (a temporary file renamed over the old one): a reader never sees a
        half-written metrics.json, and a kill leaves the previous version."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            tmp.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True, default=str))
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path

    @classmethod
    def from_dict(cls, d: dict) -> RunRecord:
        """A record from a metrics.json object of any version (see the module docstring)."""
        if not isinstance(d, dict):
            raise ValueError(f"a run record is a JSON object, not {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)} - {"extra", "data"}
        kwargs = {k: d[k] for k in names if k in d}
        task = kwargs.get("task")
        # an enum-valued task may have been written as `Task.train`
        kwargs["task"] = str(task).rsplit(".", 1)[-1] if task is not None else "unknown"
        kwargs["version"] = int(d.get("version", 0))
        for key in ("val", "test"):
            if not isinstance(kwargs.get(key), dict):
                kwargs[key] = {}
        if not isinstance(kwargs.get("seed"), int):
            kwargs["seed"] = None
        kwargs["tags"] = list(kwargs.get("tags") or [])
        kwargs["plots"] = [str(p) for p in kwargs.get("plots") or []]
        extra = {k: v for k, v in d.items() if k not in names and k not in ("data", "version")}
        return cls(data=DataInfo.from_dict(d.get("data")), extra=extra, **kwargs)

    @classmethod
    def read(cls, path: str | os.PathLike) -> RunRecord:
        """Read metrics.json; a file that is not JSON or not an object raises ValueError naming
        the file."""
        path = Path(path)
        try:
            payload = json.loads(path.read_text())
        except ValueError as err:
            raise ValueError(f"{path} is not valid JSON ({err}); the job was killed while "
                             "writing it or the file was edited by hand") from err
        try:
            return cls.from_dict(payload)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err

    def metric(self, name: str) -> float | None:
        """`name` (e.g. `val/minFDE_6`) from the val or test metrics, or None."""
        for stage in (self.val, self.test):
            if name in stage:
                return float(stage[name])
        return None
