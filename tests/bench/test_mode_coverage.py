"""benchmarks/mode_coverage.py: which lateral outcomes a checkpoint's modes reach."""

import importlib.util
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "mode_coverage.py"
spec = importlib.util.spec_from_file_location("mode_coverage", SCRIPT)
mode_coverage = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mode_coverage)


def test_lateral_coverage_counts_scenes_per_side():
    # three scenes, two modes: only scene 0 has a mode to the left, none has one to the right,
    # while the ground truth goes left once and right twice
    end_y = torch.tensor([[3.0, 0.0], [0.5, -1.0], [1.0, 0.0]])
    gt_y = torch.tensor([2.5, -3.0, -2.5])
    cov = mode_coverage.lateral_coverage(end_y, gt_y, lateral=2.0)
    assert cov == pytest.approx({"gt_left": 1 / 3, "gt_right": 2 / 3, "covered_left": 1 / 3,
                                 "covered_right": 0.0})


def test_fixed_modes_are_those_that_vary_no_more_than_the_anchor():
    # the anchor's endpoint spreads over the scenes; mode 0 follows it plus a constant (fixed),
    # mode 1 spreads twice as much (it moves with the scene)
    anchor_y = torch.tensor([-1.0, 0.0, 1.0, 2.0])
    end_y = torch.stack([anchor_y + 5.0, 2.0 * anchor_y], dim=1)
    assert mode_coverage.fixed_modes(end_y, anchor_y, margin=0.1) == 1
    assert mode_coverage.fixed_modes(end_y, anchor_y, margin=2.0) == 2
