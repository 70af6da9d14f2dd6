"""mfp.Predictor: a checkpoint of `mfp.run` predicts raw global tracks exactly as task=predict does."""

from pathlib import Path

import numpy as np
import pytest
from sample_run import mfp_run

from mfp import Prediction, Predictor
from mfp.data.sources.argoverse import read_sequence
from mfp.predictor import InputRules, PredictorInputError

IDS = ["2645", "3700", "3828", "3861", "4791"]


@pytest.fixture(scope="module")
def trained(av1_sample_run):
    """The tiny real-data model and task=predict's output for all five files (one scene per
    batch, as a deployed predictor sees them)."""
    run = av1_sample_run
    out = run.tmp / "predict_all"
    mfp_run([*run.overrides(), "task=predict", f"ckpt_path={run.ckpt}", f"hydra.run.dir={out}"],
            cwd=run.tmp)
    return run.ckpt, np.load(out / "predictions.npz"), run.root


def _tracks(path: Path, steps: int = 20):
    seq = read_sequence(path)
    xy, valid = seq.grid(steps)
    return xy, valid, seq.track_type, seq.agent


def test_predictor_reproduces_task_predict_bit_for_bit(trained):
    ckpt, written, root = trained
    predictor = Predictor.from_checkpoint(ckpt)
    by_id = {str(s): i for i, s in enumerate(written["scene_id"])}
    assert sorted(by_id) == sorted(IDS)
    for sid in IDS:
        xy, valid, types, agent = _tracks(root / f"{sid}.csv")
        pred = predictor.predict(xy, valid, agent_type=types, target=agent, scene_id=sid)
        assert isinstance(pred, Prediction) and pred.scene_id == sid
        np.testing.assert_array_equal(pred.traj, written["traj"][by_id[sid]])
        np.testing.assert_array_equal(pred.probs, written["probs"][by_id[sid]])


def test_batched_prediction_matches_one_scene_at_a_time(trained):
    ckpt, _, root = trained
    predictor = Predictor.from_checkpoint(ckpt, batch_size=5)
    scenes = []
    for sid in IDS:
        xy, valid, types, agent = _tracks(root / f"{sid}.csv")
        scenes.append(dict(positions=xy, valid=valid, agent_type=types, target=agent,
                           scene_id=sid))
    batched = predictor.predict_many(scenes)
    assert [p.scene_id for p in batched] == IDS
    for p, s in zip(batched, scenes):
        single = predictor.predict(**s)
        # padding to the largest scene of the batch changes the GEMM shapes, not the function
        np.testing.assert_allclose(p.traj, single.traj, atol=1e-4)
        np.testing.assert_allclose(p.probs, single.probs, atol=1e-5)
        assert p.traj.shape == (6, 30, 2) and abs(float(p.probs.sum()) - 1) < 1e-5


def test_outputs_follow_the_tracks_frame(trained):
    """Moving every track by the same offset moves the predictions by it: the output is in the
    caller's global frame, not the target-centric one."""
    ckpt, _, root = trained
    predictor = Predictor.from_checkpoint(ckpt)
    xy, valid, types, agent = _tracks(root / "3700.csv")
    base = predictor.predict(xy, valid, agent_type=types, target=agent)
    shifted = predictor.predict(np.where(valid[..., None], xy + [1000.0, -500.0], 0.0), valid,
                                agent_type=types, target=agent)
    np.testing.assert_allclose(shifted.traj - base.traj, np.broadcast_to([1000.0, -500.0],
                               base.traj.shape), atol=1e-3)
    np.testing.assert_allclose(shifted.probs, base.probs, atol=1e-5)


def _toy_predictor() -> Predictor:
    from mfp.model import MFPNet

    net = MFPNet(hidden=16, heads=2, temporal_layers=1, social_layers=1, mode_layers=1,
                 t_h=20, t_f=30, num_modes=6)
    return Predictor(net, InputRules(t_hist=20, t_fut=30, dt=0.1, radius=50.0, max_neighbors=8))


def _straight(a: int = 3, t: int = 20) -> np.ndarray:
    steps = np.arange(t, dtype=np.float64)
    return np.stack([np.stack([steps * 1.0 + 5 * i, np.full(t, 2.0 * i)], -1)
                     for i in range(a)])


@pytest.mark.parametrize("case, match", [
    ("two_dims", "expected \\[A, T, 2\\]"),
    ("three_coords", "expected \\[A, T, 2\\]"),
    ("short", "fewer than the 20 observed steps"),
    ("nan_observed", "non-finite position at observed step"),
    ("mask_shape", "valid has shape"),
    ("target_row", "not an agent row"),
    ("target_unobserved", "not observed at the current"),
    ("agent_type_name", "is not one of"),
    ("agent_type_count", "agent_type has 2 entries"),
])
def test_bad_tracks_are_refused_with_the_reason(case, match):
    predictor = _toy_predictor()
    xy, valid, kw = _straight(), np.ones((3, 20), bool), {}
    if case == "two_dims":
        xy = xy[0]
    elif case == "three_coords":
        xy = np.concatenate([xy, xy[..., :1]], -1)
    elif case == "short":
        xy, valid = xy[:, :12], valid[:, :12]
    elif case == "nan_observed":
        xy[1, 7] = np.nan
    elif case == "mask_shape":
        valid = valid[:, :10]
    elif case == "target_row":
        kw["target"] = 3
    elif case == "target_unobserved":
        valid[0, -1] = False
    elif case == "agent_type_name":
        kw["agent_type"] = ["vehicle", "spaceship", "vehicle"]
    elif case == "agent_type_count":
        kw["agent_type"] = ["vehicle", "vehicle"]
    with pytest.raises(PredictorInputError, match=match):
        predictor.predict(xy, valid, **kw)


def test_unobserved_steps_may_hold_nan_and_longer_tracks_use_the_last_steps():
    predictor = _toy_predictor()
    xy, valid = _straight(t=20), np.ones((3, 20), bool)
    ref = predictor.predict(xy, valid)
    holes = xy.copy()
    holes[2, :5] = np.nan
    gap_valid = valid.copy()
    gap_valid[2, :5] = False
    with_gap = predictor.predict(holes, None)  # valid defaults to the finite steps
    assert np.isfinite(with_gap.traj).all()
    np.testing.assert_array_equal(with_gap.traj, predictor.predict(holes, gap_valid).traj)
    longer = np.concatenate([np.full((3, 7, 2), 123.0), xy], 1)
    np.testing.assert_array_equal(predictor.predict(longer).traj, ref.traj)


def test_annotation_headings_must_be_given():
    from mfp.model import MFPNet

    net = MFPNet(hidden=16, heads=2, temporal_layers=1, social_layers=1, mode_layers=1,
                 t_h=5, t_f=12, num_modes=5)
    predictor = Predictor(net, InputRules(t_hist=5, t_fut=12, dt=0.5, heading_min_dist=np.inf))
    xy = _straight(t=5)
    with pytest.raises(PredictorInputError, match="pass heading="):
        predictor.predict(xy)
    turned = predictor.predict(xy, heading=np.pi / 2)
    ahead = predictor.predict(xy, heading=0.0)
    assert not np.allclose(turned.traj, ahead.traj), "the given heading sets the frame"


def test_a_checkpoint_without_a_run_config_is_refused_with_the_fix(tmp_path):
    import torch

    from mfp.checkpoints import CheckpointMismatchError

    path = tmp_path / "bare.ckpt"
    torch.save({"state_dict": {}}, path)
    with pytest.raises(CheckpointMismatchError, match="carries no run config"):
        Predictor.from_checkpoint(path)


@pytest.fixture(scope="module")
def aoti_predictor(trained, tmp_path_factory):
    """The checkpoint's predictor on the AOTInductor backend, compiled into a fresh cache."""
    from mfp.export import aoti_available

    if (reason := aoti_available()) is not None:
        pytest.skip(reason)
    cache = tmp_path_factory.mktemp("aoti-cache")
    return Predictor.from_checkpoint(trained[0], backend="aoti", cache_dir=cache), cache


@pytest.mark.slow  # compiles the network with a C++ compiler (~45 s); the export tests compile one
def test_aoti_backend_predicts_what_eager_predicts(trained, aoti_predictor):
    ckpt, _, root = trained
    fast, cache = aoti_predictor
    assert fast.backend == "aoti" and len(list(cache.glob("*.aoti.pt2"))) == 1
    eager = Predictor.from_checkpoint(ckpt)
    scenes = []
    for sid in IDS:
        xy, valid, types, agent = _tracks(root / f"{sid}.csv")
        scenes.append(dict(positions=xy, valid=valid, agent_type=types, target=agent,
                           scene_id=sid))
    for got, want in zip(fast.predict_many(scenes), eager.predict_many(scenes)):
        assert got.scene_id == want.scene_id
        np.testing.assert_allclose(got.traj, want.traj, atol=1e-4, rtol=0)
        np.testing.assert_allclose(got.probs, want.probs, atol=1e-5, rtol=0)
    # the same checks as eager: bad tracks never reach the compiled code
    with pytest.raises(PredictorInputError, match="fewer than the 20 observed steps"):
        fast.predict(_straight(t=12))


@pytest.mark.slow  # compiles the network with a C++ compiler (~45 s); the export tests compile one
def test_aoti_package_is_compiled_once_and_loads_by_path(trained, aoti_predictor):
    ckpt = trained[0]
    _, cache = aoti_predictor
    (package,) = cache.glob("*.aoti.pt2")
    stamp = package.stat().st_mtime_ns
    again = Predictor.from_checkpoint(ckpt, backend="aoti", cache_dir=cache)
    assert again.backend == "aoti" and package.stat().st_mtime_ns == stamp  # reused
    by_path = Predictor.from_checkpoint(ckpt, backend="aoti", package=package)
    xy = _straight(t=20)
    np.testing.assert_array_equal(by_path.predict(xy).traj, again.predict(xy).traj)


def test_aoti_packages_that_do_not_fit_are_refused(trained, tmp_path):
    from mfp.export import AotiPackageError

    ckpt = trained[0]
    damaged = tmp_path / "damaged.aoti.pt2"
    damaged.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(AotiPackageError, match="not a loadable AOTInductor package"):
        Predictor.from_checkpoint(ckpt, backend="aoti", package=damaged)
    with pytest.raises(ValueError, match="use one of eager, aoti"):
        Predictor.from_checkpoint(ckpt, backend="tensorrt")
    with pytest.raises(ValueError, match="pass backend='aoti'"):
        Predictor.from_checkpoint(ckpt, package=damaged)


@pytest.mark.slow  # needs the compiled package of aoti_predictor (~90 s on an AMD core)
def test_a_package_of_another_network_is_refused(aoti_predictor):
    from mfp.export import AotiPackageError

    (package,) = aoti_predictor[1].glob("*.aoti.pt2")
    other = _toy_predictor()  # same architecture and time settings, other weights
    with pytest.raises(AotiPackageError, match="does not reproduce this network"):
        other.use_aoti(package)
    assert other.backend == "eager"
