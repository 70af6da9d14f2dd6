"""mfp/bench/backends.py: the compile options follow the config keys."""

from __future__ import annotations

import pytest

from mfp.bench.backends import compile_options, make_runner


def test_compile_options_map_the_config_keys() -> None:
    off = {"compile_mode": None, "compile_freezing": False, "compile_cpp_wrapper": False}
    assert compile_options(off) == {}
    assert compile_options({**off, "compile_cpp_wrapper": True}) == {"cpp_wrapper": True}
    both = compile_options({"compile_mode": "max-autotune-no-cudagraphs",
                            "compile_freezing": True, "compile_cpp_wrapper": True})
    assert both["max_autotune"] is True and both["freezing"] is True and both["cpp_wrapper"]


def test_unknown_backend_lists_the_known_ones(small_net, bench_cfg, scenes, tmp_path) -> None:
    with pytest.raises(ValueError, match="eager, compile, onnxruntime"):
        make_runner(small_net(), "tensorrt", bench_cfg(), scenes, tmp_path)
