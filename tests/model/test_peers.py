"""The CRAT-Pred timing peer (mfp/model/peers.py): its published size, the crystal graph
convolution as torch_geometric documents it, and the invariances of a per-scene model."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mfp.data.batch import SceneBatch
from mfp.model.peers import CratPred, CrystalGraphConv


def scenes(agents: list[int], t_h: int = 20, pad_to: int | None = None, seed: int = 0
           ) -> SceneBatch:
    """Random scenes with the given agent counts, padded to `pad_to` slots; the neighbours miss
    a few leading steps."""
    g = torch.Generator().manual_seed(seed)
    b, a, slots = len(agents), max(agents), pad_to or max(agents)
    hist = F.pad(torch.randn(b, a, t_h, 4, generator=g) * 3, (0, 0, 0, 0, 0, slots - a))
    agent_mask = torch.arange(slots)[None] < torch.tensor(agents)[:, None]
    hist_mask = agent_mask[:, :, None].expand(b, slots, t_h).clone()
    hist_mask[:, 1:, :3] = False
    hist = hist * hist_mask[..., None]
    return SceneBatch(hist=hist, hist_mask=hist_mask, agent_mask=agent_mask,
                      agent_type=torch.zeros(b, a, dtype=torch.long), origin=torch.zeros(b, 2),
                      heading=torch.zeros(b), scene_id=[str(i) for i in range(b)],
                      maneuver=torch.zeros(b, dtype=torch.long))


def subset(batch: SceneBatch, rows: slice | torch.Tensor, slots: slice | torch.Tensor
           ) -> SceneBatch:
    """The scenes `rows` of `batch`, with their agent slots `slots` (in that order)."""
    return SceneBatch(hist=batch.hist[rows][:, slots], hist_mask=batch.hist_mask[rows][:, slots],
                      agent_mask=batch.agent_mask[rows][:, slots],
                      agent_type=batch.agent_type[rows][:, slots], origin=batch.origin[rows],
                      heading=batch.heading[rows], scene_id=batch.scene_id[rows],
                      maneuver=batch.maneuver[rows])


def eval_net(seed: int = 0) -> CratPred:
    torch.manual_seed(seed)
    net = CratPred(t_f=30, num_modes=6)
    for conv in net.graph:  # batch-norm statistics away from the identity
        conv.bn.running_mean.uniform_(-0.5, 0.5)
        conv.bn.running_var.uniform_(0.5, 2.0)
    return net.eval()


def test_the_published_size() -> None:
    """The paper states 515K parameters (latent 128, 2 graph layers, 4 heads, 6 modes)."""
    assert sum(p.numel() for p in CratPred().parameters()) == 514_920


def test_graph_conv_is_the_documented_formula() -> None:
    """x_i' = x_i + BN(sum_{j != i} sigmoid(z W_f + b_f) * softplus(z W_s + b_s)),
    z = [x_i, x_j, e_ij] (torch_geometric's CGConv), computed here node by node."""
    torch.manual_seed(0)
    conv = CrystalGraphConv(8, 2).eval()
    conv.bn.running_mean.uniform_(-1, 1)
    conv.bn.running_var.uniform_(0.5, 2)
    x, pos = torch.randn(5, 8), torch.randn(5, 2)
    senders, receivers = CratPred.scene_edges(torch.ones(1, 5, dtype=torch.bool))
    got = conv(x, senders, receivers, pos[receivers] - pos[senders])
    for i in range(5):
        total = torch.zeros(8)
        for j in range(5):
            if j != i:
                z = torch.cat([x[i], x[j], pos[i] - pos[j]])
                total += torch.sigmoid(conv.lin_f(z)) * F.softplus(conv.lin_s(z))
        want = x[i] + (total - conv.bn.running_mean) / torch.sqrt(
            conv.bn.running_var + conv.bn.eps) * conv.bn.weight + conv.bn.bias
        torch.testing.assert_close(got[i], want, atol=1e-5, rtol=1e-5)


def test_edges_join_every_pair_of_real_agents_of_a_scene() -> None:
    mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    senders, receivers = CratPred.scene_edges(mask)
    pairs = set(zip(senders.tolist(), receivers.tolist(), strict=True))
    # real agents in batch order: scene 0 -> 0, 1, 2; scene 1 -> 3, 4
    assert pairs == {(s, r) for group in ([0, 1, 2], [3, 4]) for s in group for r in group
                     if s != r}


def test_contract_and_per_scene_invariances() -> None:
    net = eval_net()
    with torch.no_grad():
        out = net(scenes([5, 3, 1]))
        assert out["traj"].shape == out["vel"].shape == (3, 6, 30, 2)
        assert out["logits"].shape == (3, 6) and not out["logits"].any()
        torch.testing.assert_close(out["vel"][:, :, 1:],
                                   torch.diff(out["traj"], dim=2) / 0.1)
        torch.testing.assert_close(out["vel"][:, :, 0], out["traj"][:, :, 0] / 0.1)
        # more padding slots, and a scene alone instead of in a batch: the same predictions
        padded = net(scenes([5, 3, 1], pad_to=8))
        torch.testing.assert_close(padded["traj"], out["traj"], atol=1e-5, rtol=1e-5)
        alone = net(subset(scenes([5, 3, 1]), slice(1, 2), slice(0, 3)))
        torch.testing.assert_close(alone["traj"][0], out["traj"][1], atol=1e-5, rtol=1e-5)
        # the neighbours' order does not matter (the target's slot does)
        first = scenes([5])
        shuffled = subset(first, slice(0, 1), torch.tensor([0, 3, 1, 4, 2]))
        torch.testing.assert_close(net(shuffled)["traj"], net(first)["traj"],
                                   atol=1e-5, rtol=1e-5)


def test_it_trains() -> None:
    net = eval_net().train()
    batch = scenes([5, 3, 1])
    out = net(batch)
    (out["traj"].square().mean() + out["vel"].square().mean()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all()
               for p in net.parameters())
