"""benchmarks/backends.py: runner names with suffixes set that runner's bench options alone."""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "backends.py"
spec = importlib.util.spec_from_file_location("backends_script", SCRIPT)
backends_script = importlib.util.module_from_spec(spec)
spec.loader.exec_module(backends_script)

BASE = {"compile_freezing": False, "compile_mode": None, "threads": 2}


def test_suffixes_set_freezing_and_mode_for_one_runner():
    assert backends_script.runner_options("aoti", BASE) == ("aoti", BASE)
    backend, options = backends_script.runner_options("aoti:frozen:autotune", BASE)
    assert backend == "aoti" and options == {"compile_freezing": True,
                                             "compile_mode": "max-autotune-no-cudagraphs",
                                             "threads": 2}
    assert backends_script.runner_options("compile:unfrozen", {**BASE, "compile_freezing": True}
                                          )[1]["compile_freezing"] is False
    assert BASE["compile_freezing"] is False  # the shared options are not modified


def test_an_unknown_suffix_names_the_known_ones():
    with pytest.raises(SystemExit, match=":frozen, :unfrozen, :autotune"):
        backends_script.runner_options("aoti:fast", BASE)
