"""Submission files from global-frame predictions: Argoverse 1 h5, nuScenes JSON, AV2 parquet.

Every writer takes the predictions already mapped back to the data set's global frame
(`mfp.data.frames.to_global_frame_batch(traj, batch.origin, batch.heading)`), gathered from every
rank, as arrays `traj [N, K, T_f, 2]` and `probs [N, K]` (modes in the model's order) plus the N
scene ids the readers gave the scenes. Files are written to a temporary name and renamed, so an
interrupted write never leaves a truncated submission. Each format has a reader for round trips.

- Argoverse 1 (`write_argoverse_h5`): the layout of argoverse-api's `generate_forecasting_h5`:
  one dataset `argoverse_forecasting`, float64 rows `[seq_id, x, y, prob]`, K * 30 rows per
  sequence, modes in order, gzip level 9. Needs h5py (`pip install h5py`), imported only here.
- nuScenes (`write_nuscenes_json`): a JSON list of `{instance, sample, prediction [K][12][2],
  probabilities [K]}`, as nuscenes-devkit's `Prediction.serialize` writes; the scene id is the
  challenge token `<instance>_<sample>`.
- Argoverse 2 (`write_av2_parquet`): the table `ChallengeSubmission.to_parquet` writes: one row
  per mode with `scenario_id, track_id, probability, predicted_trajectory_x [60],
  predicted_trajectory_y [60]`; the scene id is `<scenario_id>/<track_id>` (the AV2 reader's),
  and each track's probabilities must sum to 1 (the challenge checks this).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

AV1_DATASET = "argoverse_forecasting"
AV2_COLUMNS = ("scenario_id", "track_id", "probability", "predicted_trajectory_x",
               "predicted_trajectory_y")


def _as_arrays(scene_ids: Sequence[str], traj, probs, t_fut: int, fmt: str):
    traj = np.asarray(traj.detach().cpu() if hasattr(traj, "detach") else traj, np.float64)
    probs = np.asarray(probs.detach().cpu() if hasattr(probs, "detach") else probs, np.float64)
    ids = [str(s) for s in scene_ids]
    if traj.ndim != 4 or traj.shape[2:] != (t_fut, 2):
        raise ValueError(f"{fmt} submission: traj has shape {traj.shape}, expected [N, K, {t_fut}, 2] "
                         "(global-frame positions, K modes)")
    n, k = traj.shape[:2]
    if probs.shape != (n, k):
        raise ValueError(f"{fmt} submission: probs has shape {probs.shape}, expected {(n, k)} "
                         "(one probability per mode; apply softmax to the logits)")
    if len(ids) != n:
        raise ValueError(f"{fmt} submission: {len(ids)} scene ids for {n} predictions")
    if len(set(ids)) != n:
        dup = next(s for s in ids if ids.count(s) > 1)
        raise ValueError(f"{fmt} submission: scene id {dup!r} appears more than once (predictions "
                         "gathered twice from the same rank?)")
    if not (np.isfinite(traj).all() and np.isfinite(probs).all()):
        raise ValueError(f"{fmt} submission: predictions hold NaN/inf")
    if (probs < 0).any():
        raise ValueError(f"{fmt} submission: probabilities must be >= 0 (apply softmax to the logits)")
    return ids, traj, probs


def write_predictions_npz(path: str | os.PathLike, scene_ids: Sequence[str], traj,
                          probs) -> Path:
    """`predictions.npz` (scene_id [N], traj [N, K, T_f, 2] global, probs [N, K]), atomically."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append .npz to a name
            np.savez(f, scene_id=np.array(list(scene_ids)), traj=traj, probs=probs)

    return _atomic(path, write)


def completeness(expected: Sequence[str], written: Sequence[str],
                 skipped: Sequence[dict] = ()) -> dict:
    """What a submission lacks against its split: `{"count", "ids", "skipped_inputs"}`.

    `expected` are the scene ids of the split's cache, `written` the ids in the file and
    `skipped` the inputs the build left out (`SceneSource.skip_report`: file and reason), which
    never became scenes; `count` is missing scenes plus skipped inputs. An id written twice is an
    error: a submission must not hold two answers for one scene.
    """
    seen: set[str] = set()
    twice = sorted({i for i in written if i in seen or seen.add(i)})
    if twice:
        raise ValueError(f"{len(twice)} scene ids are written twice (first {twice[:5]}): the "
                         "predictions were gathered with duplicates")
    missing = [i for i in expected if i not in seen]
    skipped = [dict(r) for r in skipped]
    return {"count": len(missing) + len(skipped), "ids": missing, "skipped_inputs": skipped}


def _atomic(path: str | os.PathLike, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _h5py():
    try:
        import h5py
    except ImportError as err:
        raise ImportError("writing or reading an Argoverse 1 submission (.h5) needs h5py: "
                          "pip install h5py") from err
    return h5py


# ----------------------------------------------------------------------------- Argoverse 1
def write_argoverse_h5(path: str | os.PathLike, scene_ids: Sequence[str], traj, probs) -> Path:
    """Argoverse 1 forecasting submission; scene ids are the sequence ids (CSV stems, integers)."""
    h5py = _h5py()
    ids, traj, probs = _as_arrays(scene_ids, traj, probs, 30, "Argoverse 1")
    try:
        seq = np.array([int(s) for s in ids], np.float64)
    except ValueError as err:
        raise ValueError(f"Argoverse 1 submission: scene ids must be the integer sequence ids (CSV "
                         f"file stems); got {err}") from err
    n, k, t, _ = traj.shape
    rows = np.empty((n, k, t, 4), np.float64)
    rows[..., 0] = seq[:, None, None]
    rows[..., 1:3] = traj.astype(np.float32)  # the official helper stores float32 positions
    rows[..., 3] = probs[:, :, None]

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            f.create_dataset(AV1_DATASET, data=rows.reshape(-1, 4), compression="gzip",
                             compression_opts=9)

    return _atomic(path, write)


def read_argoverse_h5(path: str | os.PathLike) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{seq_id: (traj [K, 30, 2], probs [K])} from an Argoverse 1 submission file."""
    h5py = _h5py()
    with h5py.File(path, "r") as f:
        if AV1_DATASET not in f:
            raise ValueError(f"{path}: no dataset {AV1_DATASET!r} (has {list(f)}); not an Argoverse 1 "
                             "forecasting submission")
        rows = np.asarray(f[AV1_DATASET])
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    seq = rows[:, 0]
    starts = np.flatnonzero(np.r_[True, seq[1:] != seq[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(rows)]):
        block = rows[a:b].reshape(-1, 30, rows.shape[1])
        out[int(seq[a])] = (block[..., 1:3], block[:, 0, 3] if rows.shape[1] > 3 else None)
    return out


# ----------------------------------------------------------------------------- nuScenes
def write_nuscenes_json(path: str | os.PathLike, scene_ids: Sequence[str], traj, probs) -> Path:
    """nuScenes prediction submission; scene ids are challenge tokens `<instance>_<sample>`."""
    ids, traj, probs = _as_arrays(scene_ids, traj, probs, 12, "nuScenes")
    records = []
    for sid, tr, pr in zip(ids, traj, probs):
        instance, _, sample = sid.partition("_")
        if not instance or not sample:
            raise ValueError(f"nuScenes submission: scene id {sid!r} is not a challenge token "
                             "'<instance>_<sample>'")
        records.append({"instance": instance, "sample": sample, "prediction": tr.tolist(),
                        "probabilities": pr.tolist()})
    return _atomic(path, lambda tmp: tmp.write_text(json.dumps(records)))


def read_nuscenes_json(path: str | os.PathLike) -> list[dict]:
    """The records of a nuScenes submission, with `prediction` / `probabilities` as arrays."""
    records = json.loads(Path(path).read_text())
    for r in records:
        r["prediction"] = np.asarray(r["prediction"], np.float64)
        r["probabilities"] = np.asarray(r["probabilities"], np.float64)
    return records


# ----------------------------------------------------------------------------- Argoverse 2
def write_av2_parquet(path: str | os.PathLike, scene_ids: Sequence[str], traj, probs,
                      track_ids: Sequence[str] | None = None) -> Path:
    """AV2 motion forecasting submission (`ChallengeSubmission.to_parquet`'s table).

    Scene ids are `<scenario_id>/<track_id>`; pass `track_ids` when the ids are plain scenario ids.
    """
    import pyarrow as pa  # only AV2 submissions need pyarrow; a slow import for everyone else
    import pyarrow.parquet as pq

    ids, traj, probs = _as_arrays(scene_ids, traj, probs, 60, "Argoverse 2")
    if track_ids is None:
        pairs = [sid.rpartition("/")[::2] for sid in ids]
        if any(not s or not t for s, t in pairs):
            bad = next(sid for sid, (s, t) in zip(ids, pairs) if not s or not t)
            raise ValueError(f"Argoverse 2 submission: scene id {bad!r} is not "
                             "'<scenario_id>/<track_id>'; pass track_ids")
    else:
        if len(track_ids) != len(ids):
            raise ValueError(f"Argoverse 2 submission: {len(track_ids)} track ids for {len(ids)} scenes")
        pairs = list(zip(ids, (str(t) for t in track_ids)))
    sums = probs.sum(1)
    if not np.isclose(sums, 1.0).all():
        i = int(np.flatnonzero(~np.isclose(sums, 1.0))[0])
        raise ValueError(f"Argoverse 2 submission: probabilities of {ids[i]!r} sum to {sums[i]:.6f}; "
                         "the challenge requires 1 per track (apply softmax to the logits)")
    n, k, t, _ = traj.shape
    table = pa.table({
        "scenario_id": pa.array(np.repeat([s for s, _ in pairs], k).tolist(), pa.string()),
        "track_id": pa.array(np.repeat([tr for _, tr in pairs], k).tolist(), pa.string()),
        "probability": pa.array(probs.reshape(-1), pa.float64()),
        "predicted_trajectory_x": pa.array(list(traj[..., 0].reshape(n * k, t)), pa.list_(pa.float64())),
        "predicted_trajectory_y": pa.array(list(traj[..., 1].reshape(n * k, t)), pa.list_(pa.float64())),
    })
    return _atomic(path, lambda tmp: pq.write_table(table, tmp))


def read_av2_parquet(path: str | os.PathLike) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """{scenario_id: {track_id: (traj [K, 60, 2], probs [K])}}, modes in file order."""
    import pyarrow.parquet as pq  # only AV2 submissions need pyarrow

    table = pq.read_table(path)
    missing = [c for c in AV2_COLUMNS if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: columns {missing} missing; not an AV2 submission")
    cols = {c: table.column(c).to_pylist() for c in AV2_COLUMNS}
    grouped: dict[str, dict[str, list]] = {}
    for s, t, p, x, y in zip(*(cols[c] for c in AV2_COLUMNS)):
        grouped.setdefault(s, {}).setdefault(t, []).append((p, x, y))
    return {s: {t: (np.stack([np.stack([x, y], -1) for _, x, y in rows]),
                    np.array([p for p, _, _ in rows]))
                for t, rows in tracks.items()}
            for s, tracks in grouped.items()}
