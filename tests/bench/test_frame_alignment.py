"""benchmarks/frame_alignment.py: how far the frame's axis is from the target's motion."""

import importlib.util
import math
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "frame_alignment.py"
spec = importlib.util.spec_from_file_location("frame_alignment", SCRIPT)
frame_alignment = importlib.util.module_from_spec(spec)
spec.loader.exec_module(frame_alignment)


def test_angle_stats_read_the_tilt_against_plus_x():
    tilt = 0.1
    v = torch.tensor([[math.cos(tilt), math.sin(tilt)], [math.cos(-tilt), math.sin(-tilt)],
                      [2.0, 0.0]])
    mean_abs, std = frame_alignment.angle_stats(v)
    assert mean_abs == pytest.approx(2 * tilt / 3, rel=1e-6)
    assert std == pytest.approx(float(torch.tensor([tilt, -tilt, 0.0]).std()), rel=1e-6)
    assert frame_alignment.angle_stats(torch.tensor([[1.0, 0.0], [5.0, 0.0]])) == (0.0, 0.0)
