"""nuScenes prediction: the v1.0 JSON tables and the prediction challenge split -> one scene per token.

Reads the release as it ships (`data.root`):
- `root/<version>/{sample,sample_annotation,instance,category,scene,log}.json` (v1.0-trainval
  or v1.0-mini), directly with `json`: no nuscenes-devkit at run time (it pins numpy < 2);
- `root/maps/prediction/prediction_scenes.json` from the map expansion, keyed by scene name:
  `{"scene-0061": ["<instance>_<sample>", ...], ...}`.
2 Hz, 4 past + current, 12 future; the target is the token's instance, its neighbours the other
annotated agents of the token's sample.

Splits: `mfp.data.sources.nuscenes_splits` derives the challenge splits exactly as the devkit's
`get_prediction_challenge_split` does. `splits` maps the data module's train/val/test onto
challenge split names; left unset it follows `version`: v1.0-trainval -> train / train_val / val
(the challenge's held-out test set is not in prediction_scenes.json; published numbers are on
val), v1.0-mini -> mini_train / mini_val / mini_val. A scene with tokens in the split whose name
the version's scene.json lacks (challenge `train` asked of v1.0-mini, say) is an `InputError`
naming the scene, or under `on_error=skip` one counted skip per scene.

Choices the format leaves open and how we resolved them:
- Time grid: the scene's chain of samples (`prev`/`next`) around the token's sample; an agent
  is observed at a step when it has an annotation in that sample. The devkit's PredictHelper
  walks the instance's own annotation chain within 2 s (6 s) plus a 0.15 s buffer; on regular
  2 Hz data both give the same positions in the same order, and a missing annotation here is a
  masked step rather than a shift of the later ones.
- Neighbours: annotations of the current sample whose category starts with one of
  `neighbor_categories` (vehicles and humans by default: cones and barriers are not agents),
  nearest first, within `radius`, at most `max_neighbors`. Types: vehicle.bicycle and
  vehicle.motorcycle -> cyclist, other vehicle.* -> vehicle, human.* -> pedestrian, else other.
  The ego vehicle is not an annotation and is not added (its pose table is not read).
- Heading: nuScenes boxes carry a yaw, so by default (`heading: annotation`) the frame's +x
  axis is the target's box yaw at the current sample (as the devkit's agent frame); `motion`
  estimates it from positions like the map-free sources do.
- Tables are loaded once per worker process and indexed by token (module-level cache keyed by
  the files' sizes and mtimes); they are never pickled with the source. The parent process reads
  only scene.json and prediction_scenes.json (to list the tokens).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from mfp.data.batch import AGENT_TYPES, Scene
from mfp.data.sources._inputs import (
    InputError,
    SkipReporting,
    check_on_error,
    check_skip_fraction,
    chunks,
)
from mfp.data.sources.base import SceneSource, Timing, file_list_fingerprint
from mfp.data.sources.nuscenes_splits import (
    CHALLENGE_SPLITS,
    DEFAULT_SPLITS,
    SPLIT_FILE,
    challenge_scenes,
    read_prediction_scenes,
    scene_list_key,
)
from mfp.data.sources.nuscenes_tables import TABLES, NuScenesTables, load_tables, scene_names
from mfp.data.tracks import scenes_from_tracks

_T = {name: i for i, name in enumerate(AGENT_TYPES)}
READER_VERSION = 3  # 3: challenge splits from the devkit's scene lists (scene-keyed split file)


def agent_type(category: str) -> int:
    if category.startswith(("vehicle.bicycle", "vehicle.motorcycle")):
        return _T["cyclist"]
    if category.startswith("vehicle."):
        return _T["vehicle"]
    if category.startswith("human."):
        return _T["pedestrian"]
    return _T["other"]


def quaternion_yaw(q) -> float:
    """Yaw (rotation about z) of a nuScenes quaternion [w, x, y, z]."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def token_scene(db: NuScenesTables, token: str, timing: Timing, neighbor_categories: tuple,
                radius: float | None, max_neighbors: int | None, heading: str,
                where: str) -> Scene:
    """The scene of one challenge token `<instance>_<sample>` (see the module docstring)."""
    fix = ("The token must name an instance annotated in that sample of data.source.version's "
           "tables; is prediction_scenes.json from the same release? Or set "
           "data.source.on_error=skip")
    instance, _, sample = token.partition("_")
    if not instance or not sample:
        raise InputError(where, f"token {token!r} is not '<instance>_<sample>'", fix, field="token")
    if sample not in db.sample or (instance, sample) not in db.ann:
        raise InputError(where, f"token {token!r} has no annotation in sample_annotation.json", fix,
                         field="token")
    t_h, t_f = timing.t_hist, timing.t_fut
    grid: list[str | None] = [None] * (t_h + t_f)
    grid[t_h - 1] = sample
    def linked(token: str, key: str) -> str | None:
        link = db.sample[token][key]
        if link and link not in db.sample:
            raise InputError(db.dir / "sample.json", f"sample {token!r} links to {link!r}, which is "
                             "not in the table", "Re-extract the table", field=key)
        return link or None

    for k in range(t_h - 2, -1, -1):
        grid[k] = linked(grid[k + 1], "prev") if grid[k + 1] else None
    for k in range(t_h, t_h + t_f):
        grid[k] = linked(grid[k - 1], "next") if grid[k - 1] else None
    current = db.ann[(instance, sample)]
    others = [r for r in db.by_sample[sample] if r["instance_token"] != instance
              and db.instance_category.get(r["instance_token"], "").startswith(neighbor_categories)]
    cur_xy = np.array([r["translation"][:2] for r in [current] + others], np.float64)
    d = np.hypot(*(cur_xy[1:] - cur_xy[0]).T) if others else np.zeros(0)
    order = np.argsort(d, kind="stable")
    if radius is not None:
        order = order[d[order] <= radius]
    if max_neighbors is not None:
        order = order[:max_neighbors]
    agents = [instance] + [others[i]["instance_token"] for i in order]
    xy = np.zeros((len(agents), t_h + t_f, 2))
    valid = np.zeros((len(agents), t_h + t_f), bool)
    for a, inst in enumerate(agents):
        for k, s in enumerate(grid):
            r = db.ann.get((inst, s)) if s else None
            if r is not None:
                xy[a, k] = r["translation"][:2]
                valid[a, k] = True
    if not valid[0, -1]:
        raise InputError(where, f"token {token!r}: the target has no annotation {t_f} samples "
                         "ahead (challenge tokens always have a 6 s future)", fix, field="token")
    types = np.array([agent_type(db.instance_category.get(i, "")) for i in agents])
    yaw = quaternion_yaw(current["rotation"])
    return scenes_from_tracks(
        xy[None], valid[None], np.array([len(agents)]), types[None], t_hist=t_h, dt=timing.dt,
        scene_ids=[token], heading_min_dist=math.inf if heading == "annotation" else 0.5,
        heading_fallback=yaw,
    )[0]


class NuScenesSource(SkipReporting, SceneSource):
    """nuScenes prediction challenge scenes.

    Args:
        root: the nuScenes folder (holding `<version>/` and `maps/prediction/`).
        version: the table folder, v1.0-trainval or v1.0-mini.
        splits: data-module split -> challenge split (train, train_val, val, mini_train,
            mini_val); None: `DEFAULT_SPLITS[version]`.
        neighbor_categories: category prefixes that count as agents.
        radius, max_neighbors: neighbour selection at the current sample (None: no limit).
        heading: "annotation" (box yaw) or "motion" (from positions).
        tokens_per_unit: challenge tokens per work unit.
        on_error, skip_report_dir, max_skip_fraction: as for `ArgoverseSource` (a bad token is
            skipped and counted).
    """

    name = "nuscenes"
    reader_version = READER_VERSION
    timing = Timing(dt=0.5, t_hist=5, t_fut=12)

    def __init__(self, root: str | os.PathLike | None = None, version: str = "v1.0-trainval",
                 splits: dict | None = None, neighbor_categories=("vehicle.", "human."),
                 radius: float | None = None, max_neighbors: int | None = 64,
                 heading: str = "annotation", tokens_per_unit: int = 256, on_error: str = "raise",
                 skip_report_dir: str | None = None, max_skip_fraction: float = 0.05):
        if heading not in ("annotation", "motion"):
            raise ValueError(f"data.source.heading={heading!r}: use 'annotation' or 'motion'")
        self.root = None if root is None else str(root)
        self.version = version
        if splits is None and version not in DEFAULT_SPLITS:
            raise ValueError(f"data.source.version={version!r} has no default challenge splits "
                             f"(only {', '.join(DEFAULT_SPLITS)} have): set data.source.splits, "
                             "e.g. '{train: mini_train, val: mini_val, test: mini_val}'")
        self.split_names = dict(DEFAULT_SPLITS[version] if splits is None else splits)
        for split, name in self.split_names.items():
            if name not in CHALLENGE_SPLITS:
                raise ValueError(f"data.source.splits.{split}={name!r} is not a challenge split "
                                 f"({', '.join(CHALLENGE_SPLITS)})")
        self.neighbor_categories = tuple(neighbor_categories)
        self.radius = None if radius is None else float(radius)
        self.max_neighbors = None if max_neighbors is None else int(max_neighbors)
        self.heading = heading
        # the frame's heading: the box yaw (never from motion), or estimated like the others
        self.heading_min_dist = math.inf if heading == "annotation" else 0.5
        self.tokens_per_unit = int(tokens_per_unit)
        self.on_error = check_on_error(on_error)
        self.skip_report_dir = skip_report_dir
        self.max_skip_fraction = check_skip_fraction(max_skip_fraction)

    @property
    def configs(self) -> dict[str, str]:
        return dict(self.split_names)

    def _paths(self) -> tuple[Path, Path]:
        layout = (f"root/{self.version}/{{{','.join(TABLES)}}}.json and "
                  "root/maps/prediction/prediction_scenes.json")
        if self.root is None:
            raise FileNotFoundError(f"data.root is not set: point it at the nuScenes folder ({layout})")
        root = Path(self.root).expanduser()
        tables, split_file = root / self.version, root / SPLIT_FILE
        if not tables.is_dir():
            raise FileNotFoundError(f"{tables} does not exist: data.root={self.root} should hold "
                                    f"{layout} (set data.source.version=v1.0-mini for the mini set)")
        missing = [n for n in TABLES if not (tables / f"{n}.json").is_file()]
        if missing:
            raise FileNotFoundError(f"{tables} lacks {', '.join(m + '.json' for m in missing)}: "
                                    f"data.root={self.root} should hold {layout}")
        if not split_file.is_file():
            raise FileNotFoundError(f"{split_file} does not exist: the prediction challenge split "
                                    "ships in the nuScenes map expansion / prediction download; "
                                    f"data.root should hold {layout}")
        return tables, split_file

    def tokens(self, split: str) -> list[str]:
        """The challenge tokens of `split`, as `get_prediction_challenge_split` lists them, less
        those of scenes this version lacks (an error, or counted skips under on_error=skip)."""
        if split not in self.split_names:
            raise KeyError(f"nuScenes split {split!r} is not configured; data.source.splits has "
                           f"{sorted(self.split_names)}")
        tables, split_file = self._paths()
        name = self.split_names[split]
        listed = read_prediction_scenes(split_file)
        known = scene_names(tables)
        scenes = challenge_scenes(name)
        missing = [s for s in scenes if listed.get(s) and s not in known]
        rec = self._recorder(split)
        for scene in missing:
            def lacks(scene=scene):
                raise InputError(
                    tables / "scene.json", f"lacks scene {scene!r}, whose {len(listed[scene])} "
                    f"tokens challenge split {name!r} takes from {split_file} ({len(missing)} of "
                    f"the split's {len(scenes)} scenes are missing)",
                    "Set data.source.version to the release holding them (v1.0-mini holds only "
                    f"the mini_train / mini_val scenes), map data.source.splits.{split} to another "
                    "challenge split, or set data.source.on_error=skip to leave them out (listed "
                    "in the skip report)")
            rec.run(f"{split_file} ({name}) scene {scene}", lacks)
        rec.flush(f"scenes of {name}")
        return [t for s in scenes if s not in missing for t in listed.get(s, [])]

    def input_count(self, split: str) -> int:
        return len(self.tokens(split))

    def work_units(self, split: str) -> list[tuple[str, ...]]:
        self._start_report(split)
        return chunks(self.tokens(split), self.tokens_per_unit)

    def load_unit(self, split: str, unit) -> list[Scene]:
        tables, split_file = self._paths()
        db = load_tables(tables)
        rec = self._recorder(split)
        where = f"{split_file} ({self.split_names[split]})"
        scenes: list[Scene] = []
        for token in unit:
            scenes.extend(rec.run(f"{where} token {token}", lambda t=token: [token_scene(
                db, t, self.timing, self.neighbor_categories, self.radius, self.max_neighbors,
                self.heading, where)]))
        rec.flush(unit[0])
        return scenes

    def fingerprint(self, split: str) -> dict:
        tables, split_file = self._paths()
        return {
            "source": self.name, "reader_version": READER_VERSION, "split": split,
            "challenge_split": self.split_names.get(split), "version": self.version,
            "challenge_scenes": scene_list_key(self.split_names.get(split)),
            "neighbor_categories": list(self.neighbor_categories), "radius": self.radius,
            "max_neighbors": self.max_neighbors, "heading": self.heading,
            "tokens_per_unit": self.tokens_per_unit, "on_error": self.on_error,
            "timing": [self.timing.dt, self.timing.t_hist, self.timing.t_fut],
            "files": file_list_fingerprint([tables / f"{n}.json" for n in TABLES] + [split_file],
                                           self.input_root()),
        }
