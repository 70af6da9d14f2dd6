"""The nuScenes prediction challenge splits, derived as nuscenes-devkit derives them, and the
reader of `maps/prediction/prediction_scenes.json` (scene name -> challenge tokens).

The challenge splits are derived exactly as nuscenes-devkit's
`nuscenes.eval.prediction.splits.get_prediction_challenge_split` does: the scene list of the split
(`nuscenes.utils.splits.create_splits_scenes()`, shipped here as
`mfp/data/sources/splits/nuscenes.json`), `train_val` = the first `NUM_IN_TRAIN_VAL` (200) scenes
of `train`, challenge `train` = the rest, `val`, `mini_train` and `mini_val` as listed; the
tokens are the scenes' lists in prediction_scenes.json concatenated in scene-list order (a scene
absent from the file has no tokens). The scene lists were generated once from
nuscenes-devkit 1.2.0 with

    python -c "import json; from nuscenes.utils.splits import create_splits_scenes; \
        print(json.dumps(create_splits_scenes()))" > mfp/data/sources/splits/nuscenes.json

and `tests/data/sources/test_nuscenes.py` compares them with the devkit wherever it imports.
`DEFAULT_SPLITS` maps the data module's train/val/test onto challenge splits per release (the
challenge's held-out test set is not in prediction_scenes.json; published numbers are on val).
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

from mfp.data.sources._inputs import InputError

SPLIT_FILE = Path("maps") / "prediction" / "prediction_scenes.json"
SCENE_LISTS = Path(__file__).with_name("splits") / "nuscenes.json"
CHALLENGE_SPLITS = ("train", "train_val", "val", "mini_train", "mini_val")
NUM_IN_TRAIN_VAL = 200  # nuscenes.eval.prediction.splits: train_val = the first 200 train scenes
DEFAULT_SPLITS = {  # data.source.version -> data-module split -> challenge split
    "v1.0-trainval": {"train": "train", "val": "train_val", "test": "val"},
    "v1.0-mini": {"train": "mini_train", "val": "mini_val", "test": "mini_val"},
}


@functools.cache
def scene_lists() -> dict[str, list[str]]:
    """The devkit's `create_splits_scenes()`: split -> scene names (train 700, val 150, test 150,
    mini_train 8, mini_val 2, ...), as shipped in `SCENE_LISTS`."""
    return json.loads(SCENE_LISTS.read_text())


def challenge_scenes(name: str) -> list[str]:
    """The scenes of prediction challenge split `name`, in the devkit's order (a new list)."""
    if name not in CHALLENGE_SPLITS:
        raise ValueError(f"{name!r} is not a challenge split ({', '.join(CHALLENGE_SPLITS)})")
    if name == "train_val":
        return scene_lists()["train"][:NUM_IN_TRAIN_VAL]
    if name == "train":
        return scene_lists()["train"][NUM_IN_TRAIN_VAL:]
    return list(scene_lists()[name])


def challenge_tokens(prediction_scenes: dict[str, list[str]], name: str) -> list[str]:
    """`get_prediction_challenge_split(name)`: the tokens of the split's scenes, in scene order."""
    return [t for scene in challenge_scenes(name) for t in prediction_scenes.get(scene, [])]


def read_prediction_scenes(path: Path) -> dict[str, list[str]]:
    """prediction_scenes.json, checked: `{scene name: ["<instance>_<sample>", ...]}`."""
    fix = ("Use maps/prediction/prediction_scenes.json as the nuScenes map expansion ships it: "
           '{"scene-0061": ["<instance>_<sample>", ...], ...}')
    try:
        table = json.loads(Path(path).read_text())
    except ValueError as err:
        raise InputError(path, f"is not valid JSON ({err})", fix) from err
    if not isinstance(table, dict):
        raise InputError(path, f"holds a {type(table).__name__}, expected an object keyed by "
                         "scene name", fix)
    if table and set(table) <= set(CHALLENGE_SPLITS):
        raise InputError(path, f"is keyed by challenge split ({', '.join(sorted(table))}), not by "
                         "scene name; mfp derives the splits from the devkit's scene lists", fix)
    for scene, tokens in table.items():
        if not isinstance(tokens, list) or not all(isinstance(t, str) for t in tokens):
            raise InputError(path, f"maps to {str(tokens)[:60]!r}, expected a list of "
                             "'<instance>_<sample>' strings", fix, field=scene)
    return table


def scene_list_key(name: str | None) -> str | None:
    """A short hash of the challenge split's scene list (a new devkit list rebuilds the cache)."""
    if name is None:
        return None
    return hashlib.sha1("\n".join(challenge_scenes(name)).encode()).hexdigest()[:16]
