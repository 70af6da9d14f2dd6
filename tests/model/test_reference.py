"""Frozen outputs of MFPNet, saved from an implementation without any of the eval-time
shortcuts (dropout skipped in eval, shared masks, fused attention calls, packed projections):
the same weights must give the same predictions (within 1e-5) and every parameter / buffer
name must still load strictly, so checkpoints trained on earlier code keep working.

`reference_outputs.pt` holds, per case: the MFPNet keyword arguments, its state_dict flattened
into one tensor (names and shapes alongside; gate outputs and mix logits set away from their
symmetric init so every branch matters), a padded batch (one scene with leading unobserved
steps, one observed only at its last step, one single-agent scene) and the eval outputs.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mfp.data.batch import SceneBatch
from mfp.model import MFPNet, fused, native

REFERENCE = torch.load(Path(__file__).with_name("reference_outputs.pt"), weights_only=True)


def _state_dict(case: dict) -> dict[str, torch.Tensor]:
    sizes = [int(torch.Size(s).numel()) for s in case["param_shapes"]]
    chunks = case["params_flat"].split(sizes)
    return {n: c.view(s) for n, c, s in zip(case["param_names"], chunks, case["param_shapes"],
                                            strict=True)}


def _batch(inputs: dict) -> SceneBatch:
    hist = inputs["hist"]
    b = hist.shape[0]
    return SceneBatch(hist=hist, hist_mask=inputs["hist_mask"], agent_mask=inputs["agent_mask"],
                      agent_type=inputs["agent_type"], origin=hist.new_zeros(b, 2),
                      heading=hist.new_zeros(b), scene_id=[], maneuver=inputs["agent_type"][:, 0])


@pytest.mark.parametrize("name", sorted(REFERENCE))
@pytest.mark.parametrize("grad_mode", ["inference", "no_grad", "inference-fused",
                                       "inference-composed"])
def test_outputs_match_frozen_reference(name: str, grad_mode: str, monkeypatch) -> None:
    """`inference-fused` lowers the size threshold of mfp.model.fused so every Linear of the
    small reference batch takes the oneDNN path (at real sizes only the large ones do);
    `inference-composed` turns the fused score-map kernel (mfp.model.native) off, which the
    other inference cases use where it builds."""
    if grad_mode == "inference-fused":
        if not fused._ONEDNN:
            pytest.skip("this torch build has no oneDNN linear primitive")
        monkeypatch.setattr(fused, "FUSED_MIN_WORK", 1)
    if grad_mode == "inference-composed":
        monkeypatch.setattr(native, "_enabled", False)
    case = REFERENCE[name]
    net = MFPNet(**case["kwargs"])
    net.load_state_dict(_state_dict(case), strict=True)  # names and shapes unchanged
    net.eval()
    ctx = torch.no_grad() if grad_mode == "no_grad" else torch.inference_mode()
    with ctx:
        out = net(_batch(case["inputs"]))
    for key, want in case["outputs"].items():
        torch.testing.assert_close(out[key], want, atol=1e-5, rtol=1e-5, msg=f"{name}: {key}")


def test_reference_covers_every_attention_mode() -> None:
    modes = {case["kwargs"].get(k, "selective" if k != "social_attention" else "dense")
             for case in REFERENCE.values()
             for k in ("temporal_attention", "spatial_attention", "social_attention")}
    assert modes == {"selective", "dense", "sparse", "weighted"}


@pytest.mark.parametrize("name", sorted(n for n, c in REFERENCE.items() if "grads_flat" in c))
def test_training_gradients_match_frozen_reference(name: str) -> None:
    """Train mode with dropout zeroed (the eval-only shortcuts must not change training)."""
    case = REFERENCE[name]
    net = MFPNet(**case["kwargs"])
    net.load_state_dict(_state_dict(case), strict=True)
    for module in net.modules():
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
        if isinstance(getattr(module, "dropout", None), float):
            module.dropout = 0.0
    net.train()
    out = net(_batch(case["inputs"]))
    loss = out["traj"].abs().mean() + out["vel"].square().mean() + out["logits"].logsumexp(-1).mean()
    loss.backward()
    params = dict(net.named_parameters())
    assert list(params) == case["grad_names"]
    got = torch.cat([params[n].grad.reshape(-1) for n in case["grad_names"]])
    torch.testing.assert_close(got, case["grads_flat"], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_each_scene_alone_matches_its_row_of_the_batch(name: str) -> None:
    """Batch 1 (the latency case) through the same packed / shared-mask paths: each reference
    scene alone gives its frozen row (its padding agents and unobserved steps included)."""
    case = REFERENCE[name]
    net = MFPNet(**case["kwargs"])
    net.load_state_dict(_state_dict(case), strict=True)
    net.eval()
    inputs = case["inputs"]
    for i in range(inputs["hist"].shape[0]):
        one = {k: v[i : i + 1] for k, v in inputs.items()}
        with torch.inference_mode():
            out = net(_batch(one))
        for key, want in case["outputs"].items():
            torch.testing.assert_close(out[key], want[i : i + 1], atol=1e-5, rtol=1e-5,
                                       msg=f"{name}: scene {i} {key}")
