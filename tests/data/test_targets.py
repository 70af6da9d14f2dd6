"""Extra training targets: a re-centred scene equals the reader's scene for that agent, built from
the same raw tracks (real Argoverse 1 CSVs), and only training batches are expanded."""

import dataclasses

import numpy as np
import pytest
import torch

from mfp.data.batch import collate_scenes
from mfp.data.datamodule import TrajectoryDataModule
from mfp.data.frames import to_global_frame_batch
from mfp.data.sources.argoverse import ArgoverseSource, read_sequence, sequence_to_scene
from mfp.data.targets import TargetExpansion, concat_batches

AV1_IDS = ("2645", "3700", "3828", "3861", "4791")


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def _reader_scenes(shared, radius):
    """(official scene, {track code: the reader's scene with that track as target}) per CSV."""
    folder = shared("argoverse1_forecasting_sample", "forecasting_sample", "data")
    timing = ArgoverseSource.timing
    out = []
    for sid in AV1_IDS:
        seq = read_sequence(folder / f"{sid}.csv")
        cut = dict(timing=timing, labeled=True, radius=radius, max_neighbors=None,
                   min_target_hist=20, heading_min_dist=0.5)
        official = sequence_to_scene(seq, **cut)
        xy, valid = seq.grid(timing.t_hist + timing.t_fut)
        full = valid.all(1)
        full[seq.agent] = False
        as_target = {int(j): sequence_to_scene(dataclasses.replace(seq, agent=int(j)), **cut)
                     for j in np.flatnonzero(full)}
        out.append((official, as_target, xy[:, timing.t_hist - 1]))
    return out


def _slot_of(official, now_xy, code: int) -> int:
    """Index of track `code` in the official scene (matched by its current global position)."""
    batch = collate_scenes([official])
    glob = to_global_frame_batch(batch.hist[:, :, -1, :2], batch.origin, batch.heading)[0]
    d = torch.linalg.vector_norm(glob - torch.as_tensor(now_xy[code]), dim=-1)
    d[~batch.agent_mask[0]] = torch.inf
    return int(d.argmin())


def _assert_same_scene(got, want, atol=1e-3):
    a = int(want.agent_mask.sum())
    assert int(got.agent_mask.sum()) == a
    assert torch.equal(got.hist_mask[:, :a], want.hist_mask)
    assert torch.equal(got.fut_mask[:, :a], want.fut_mask)
    assert torch.equal(got.agent_type[:, :a], want.agent_type)
    torch.testing.assert_close(got.hist[:, :a], want.hist, atol=atol, rtol=0)
    torch.testing.assert_close(got.fut[:, :a], want.fut, atol=atol, rtol=0)
    torch.testing.assert_close(got.origin, want.origin, atol=1e-5, rtol=0)  # float32 cache
    assert float(_wrap(got.heading - want.heading).abs().max()) < 1e-4
    assert torch.equal(got.maneuver, want.maneuver)
    # padding stays exactly zero
    assert not got.hist[:, a:].any() and not got.fut[:, a:].any() and not got.agent_mask[:, a:].any()


def test_recentred_scene_equals_the_readers_scene_for_that_agent(shared):
    expand = TargetExpansion(radius=None, max_neighbors=None, heading_min_dist=0.5)
    checked = 0
    for official, as_target, now_xy in _reader_scenes(shared, radius=None):
        batch = collate_scenes([official])
        for code, want in as_target.items():
            slot = _slot_of(official, now_xy, code)
            got = expand.recentre(batch, torch.tensor([0]), torch.tensor([slot]))
            _assert_same_scene(got, collate_scenes([want]))
            checked += 1
    assert checked >= 20  # the five files hold dozens of fully observed neighbours


def test_radius_keeps_the_agents_of_both_neighbourhoods(shared):
    """With the reader's radius, the re-centred scene holds exactly the reader's agents that the
    official scene had cached (tracks near the new target but far from the AGENT are absent)."""
    expand = TargetExpansion(radius=50.0, max_neighbors=None, heading_min_dist=0.5)
    missing = 0
    for official, as_target, now_xy in _reader_scenes(shared, radius=50.0):
        batch = collate_scenes([official])
        for code, want in as_target.items():
            if np.hypot(*(now_xy[code] - official.origin)) > 50.0:
                continue  # not cached: the reader never put it in the official scene
            slot = _slot_of(official, now_xy, code)
            got = expand.recentre(batch, torch.tensor([0]), torch.tensor([slot]))
            want_b = collate_scenes([want])
            g_now = to_global_frame_batch(want_b.hist[:, :, -1, :2], want_b.origin, want_b.heading)[0]
            cached = torch.linalg.vector_norm(
                g_now - torch.as_tensor(official.origin), dim=-1) <= 50.0 + 1e-6
            cached &= want_b.agent_mask[0]
            missing += int((want_b.agent_mask[0] & ~cached).sum())
            assert int(got.agent_mask.sum()) == int(cached.sum())
            g_got = to_global_frame_batch(got.hist[:, :, -1, :2], got.origin, got.heading)[0]
            torch.testing.assert_close(g_got[got.agent_mask[0]], g_now[cached], atol=1e-3, rtol=0)
    assert missing > 0  # the case the docstring warns about does occur on real scenes


def test_expansion_appends_only_eligible_agents_after_the_originals(shared):
    official = [o for o, _, _ in _reader_scenes(shared, radius=50.0)]
    batch = collate_scenes(official)
    expand = TargetExpansion(radius=50.0, max_neighbors=64)
    eligible = expand.eligible(batch)
    assert not eligible[:, 0].any() and not (eligible & ~batch.agent_mask).any()
    out = expand(batch)
    n = int(eligible.sum())
    assert out.batch_size == batch.batch_size + n
    assert torch.equal(out.hist[:batch.batch_size], batch.hist)
    assert out.scene_id[:batch.batch_size] == batch.scene_id
    assert all("#agent" in s for s in out.scene_id[batch.batch_size:])
    out.validate()
    # every new target is at its own origin, observed over the whole history and future
    assert out.hist[batch.batch_size:, 0, -1, :2].abs().max() < 1e-5
    assert out.fut_mask[batch.batch_size:, 0].all()
    capped = TargetExpansion(radius=50.0, max_neighbors=64, max_per_scene=2)(batch)
    per_scene = torch.minimum(eligible.sum(1), torch.tensor(2))
    assert capped.batch_size == batch.batch_size + int(per_scene.sum())


def test_agent_types_and_history_filters(shared):
    batch = collate_scenes([o for o, _, _ in _reader_scenes(shared, radius=50.0)])
    only_av = TargetExpansion(agent_types=["ego"]).eligible(batch)
    assert int(only_av.sum()) <= batch.batch_size  # one AV per sequence at most
    assert (batch.agent_type[only_av] == 4).all()
    loose = TargetExpansion(min_hist=1, full_future=False).eligible(batch)
    strict = TargetExpansion().eligible(batch)
    assert (strict & ~loose).sum() == 0 and loose.sum() >= strict.sum()
    with pytest.raises(ValueError, match="agent_types"):
        TargetExpansion(agent_types=["truck"])
    with pytest.raises(ValueError, match="max_per_scene"):
        TargetExpansion(max_per_scene=0)


def test_min_travel_keeps_only_agents_that_move_that_far(shared):
    """On real Argoverse 1 scenes: the rule drops the parked neighbours and keeps the movers,
    by the distance from each agent's current to its last future position."""
    batch = collate_scenes([o for o, _, _ in _reader_scenes(shared, radius=50.0)])
    everyone = TargetExpansion().eligible(batch)
    travel = (batch.fut[:, :, -1] - batch.hist[:, :, -1, :2]).norm(dim=-1)
    moving = TargetExpansion(min_travel=5.0).eligible(batch)
    assert torch.equal(moving, everyone & (travel >= 5.0))
    assert 0 < int(moving.sum()) < int(everyone.sum())  # these scenes have both kinds
    assert torch.equal(TargetExpansion(min_travel=0.0).eligible(batch), everyone)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="min_travel"):
            TargetExpansion(min_travel=bad)


def test_concat_keeps_every_scene_once(small_source, tmp_path):
    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=8, progress=False)
    dm.prepare_data()
    dm.setup("fit")
    a = dm.datasets["train"].__getitems__(list(range(4)))
    b = dm.datasets["train"].__getitems__(list(range(4)))
    both = concat_batches([a, b])
    assert both.batch_size == 8 and both.scene_id == a.scene_id + b.scene_id
    assert torch.equal(both.hist[4:], b.hist)


def test_only_training_batches_are_expanded(small_source, tmp_path):
    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=8, progress=False,
                              extra_targets=TargetExpansion(), augment_mirror=0.5)
    dm.prepare_data()
    dm.setup("fit")
    dm.setup("test")
    assert dm.extra_targets.radius == small_source.radius  # the reader's rules
    train = next(iter(dm.train_dataloader()))
    assert train.batch_size > 8 and any("#agent" in s for s in train.scene_id)
    for loader, role in ((dm.val_dataloader(), "val"), (dm.test_dataloader(), "test")):
        idx = next(iter(loader.batch_sampler))
        got = next(iter(loader))
        ref = dm.datasets[role].__getitems__(idx)
        assert got.scene_id == ref.scene_id
        assert torch.equal(got.hist, ref.hist) and torch.equal(got.fut, ref.fut)
