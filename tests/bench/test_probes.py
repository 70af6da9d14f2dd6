"""mfp/bench/probes.py: FLOPs and operator counts of a forward, the bf16 effect, training."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from mfp.bench.backends import eager_runner
from mfp.bench.probes import bf16_effect, forward_flops, operator_calls, train_throughput
from mfp.bench.scenes import make_batch, scenes_with_agents
from mfp.model import fused


class AddRelu(nn.Module):
    """Two operators called from Python, one of which (linear) runs others inside."""

    def __init__(self) -> None:
        super().__init__()
        self.proj = nn.Linear(4, 3)

    def forward(self, batch) -> dict:
        return {"traj": torch.relu(self.proj(batch.hist))}


def test_flops_are_counted_also_where_linears_run_fused(small_net, scenes, monkeypatch) -> None:
    """FlopCounterMode sees aten matmuls only; the fused oneDNN Linear must not hide them."""
    net = small_net()
    batch = make_batch(scenes_with_agents(scenes, 5), 4)
    plain = forward_flops(net, batch)
    monkeypatch.setattr(fused, "FUSED_MIN_WORK", 1)  # every Linear takes the fused path
    assert forward_flops(net, batch) == plain > 0
    assert fused._enabled  # the counter restores the switch


def test_operator_calls_count_what_python_dispatches(scenes) -> None:
    batch = make_batch(scenes, 2)
    counts = operator_calls(eager_runner(AddRelu().eval()), batch)
    assert counts["top_level"] == 2
    assert dict(counts["most_called"]) == {"aten::linear": 1, "aten::relu": 1}
    assert counts["nested"] > counts["top_level"]  # linear runs its matmul inside


def test_operator_calls_do_not_depend_on_the_batch_size(small_net, scenes) -> None:
    """The eager forward has no data-dependent control flow: the same operators whatever the
    batch (below the fused Linear's size threshold). What runs inside an operator may depend on
    the shape (a matmul picks its kernel), so only the top level is compared."""
    runner = eager_runner(small_net())
    pool = scenes_with_agents(scenes, 5)
    one, four = (operator_calls(runner, make_batch(pool, b)) for b in (1, 4))
    assert one["top_level"] == four["top_level"] > 50
    assert one["most_called"] == four["most_called"]


def test_fewer_attention_layers_dispatch_fewer_operators(small_net, scenes) -> None:
    batch = make_batch(scenes_with_agents(scenes, 5), 2)
    deep = operator_calls(eager_runner(small_net(temporal_layers=2)), batch)["top_level"]
    shallow = operator_calls(eager_runner(small_net(temporal_layers=1)), batch)["top_level"]
    assert 0 < shallow < deep


def test_bf16_effect_reports_both_precisions(small_net, scenes) -> None:
    effect = bf16_effect(small_net(), scenes[:10], batch_size=4)
    assert effect["scenes"] == 10
    assert np.isfinite(effect["fp32"]["minFDE_6"]) and np.isfinite(effect["bf16"]["minFDE_6"])
    assert effect["max_abs_traj_diff_m"] > 0  # bf16 rounds: the predictions do move


def test_train_throughput_leaves_the_mode_as_it_was(small_net, scenes) -> None:
    net = small_net()
    stats = train_throughput(net, make_batch(scenes, 4), iters=2, dt=0.1, warmup=1)
    assert stats["iters"] == 2 and stats["median_ms"] > 0
    assert not net.training
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
