"""Nothing unpickles untrusted files. Checkpoints load with `weights_only=True`, arrays
with `allow_pickle=False`, YAML with safe loaders; a scan of the source enforces it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

from mfp.checkpoints import CheckpointMismatchError, load_checkpoint

REPO = Path(__file__).resolve().parents[2]
SCANNED = ["mfp", "experiments", "benchmarks"]
# call -> (keyword, the value it must have); None: the call is never allowed
RULES = {
    "torch.load": ("weights_only", True),
    "np.load": ("allow_pickle", False), "numpy.load": ("allow_pickle", False),
    "yaml.load": ("Loader", "SafeLoader"),
    "pickle.load": None, "pickle.loads": None, "pickle.Unpickler": None,
    "cloudpickle.load": None, "cloudpickle.loads": None, "dill.load": None, "dill.loads": None,
    "joblib.load": None, "marshal.loads": None, "yaml.unsafe_load": None,
    "pd.read_pickle": None, "pandas.read_pickle": None, "shelve.open": None,
}


def dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{dotted(node.value)}.{node.attr}"
    return ""


def violations(source: str, name: str) -> list[tuple[str, str, int]]:
    out = []
    for node in ast.walk(ast.parse(source, name)):
        if not isinstance(node, ast.Call):
            continue
        call = dotted(node.func)
        if call not in RULES:
            continue
        rule = RULES[call]
        if rule is None:
            out.append((name, call, node.lineno))
            continue
        key, want = rule
        kw = {k.arg: k.value for k in node.keywords}
        value = kw.get(key)
        ok = (isinstance(value, ast.Constant) and value.value is want) if not isinstance(want, str) \
            else (value is not None and dotted(value).split(".")[-1] in (want, "C" + want))
        if not ok:
            out.append((name, call, node.lineno))
    return out


def scan() -> list[tuple[str, str, int]]:
    found = []
    for top in SCANNED:
        for path in sorted((REPO / top).rglob("*.py")):
            rel = str(path.relative_to(REPO))
            found += violations(path.read_text(), rel)
    return found


def test_no_unsafe_deserialisation_in_the_code():
    bad = scan()
    assert not bad, "unsafe loads (file, call, line): " + repr(bad)


def test_the_scan_catches_each_unsafe_form():
    snippets = {
        "torch.load(p)": 1, "torch.load(p, weights_only=False)": 1,
        "torch.load(p, weights_only=True)": 0, "np.load(p)": 1,
        "np.load(p, allow_pickle=True)": 1, "np.load(p, allow_pickle=False)": 0,
        "yaml.load(s)": 1, "yaml.load(s, Loader=yaml.Loader)": 1,
        "yaml.load(s, Loader=yaml.SafeLoader)": 0, "yaml.load(s, Loader=yaml.CSafeLoader)": 0,
        "yaml.safe_load(s)": 0, "pickle.load(f)": 1, "pickle.loads(b)": 1,
        "yaml.unsafe_load(s)": 1,
    }
    for code, n in snippets.items():
        assert len(violations(code, "x.py")) == n, code


class Boom:
    """Unpickling this runs code (creates a file): what a hostile checkpoint would do."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path(self.marker).touch, ())


def test_a_checkpoint_with_pickled_code_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "hostile.ckpt"
    torch.save({"state_dict": {}, "payload": Boom(str(marker))}, path)
    with pytest.raises(CheckpointMismatchError, match="cannot read checkpoint"):
        load_checkpoint(str(path))
    assert not marker.exists()


def test_cache_arrays_never_hold_objects(tmp_path):
    import numpy as np

    from mfp.data.cache import CachedScenes, CacheError, build_cache
    from mfp.data.sources.synthetic import SyntheticSource

    path = build_cache(SyntheticSource(num_scenes={"train": 32}, seed=1), "train", tmp_path,
                       progress=False)
    np.save(path / "hist.npy", np.array([Boom(str(tmp_path / "pwned"))], dtype=object),
            allow_pickle=True)
    with pytest.raises((CacheError, ValueError)):  # the manifest's size check, or allow_pickle
        CachedScenes(path)
    assert not (tmp_path / "pwned").exists()
