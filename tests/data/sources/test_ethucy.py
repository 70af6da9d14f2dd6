import numpy as np
import pytest
from _realdata import datamodule_from_config, shared

from mfp.data.frames import to_global_frame
from mfp.data.sources._inputs import InputError
from mfp.data.sources.ethucy import EthUcySource


def sgan_windows(path, obs=8, pred=12, min_ped=1):
    """Social-GAN's TrajectoryDataset loop, written out literally: [(frame_now, ped, xy[20, 2])]."""
    data = np.loadtxt(path)
    frames = np.unique(data[:, 0]).tolist()
    frame_data = [data[frame == data[:, 0], :] for frame in frames]
    seq_len = obs + pred
    out = []
    for idx in range(0, len(frames) - seq_len + 1):
        curr = np.concatenate(frame_data[idx:idx + seq_len], axis=0)
        considered = []
        for ped_id in np.unique(curr[:, 1]):
            ped = curr[curr[:, 1] == ped_id, :]
            pad_front = frames.index(ped[0, 0]) - idx
            pad_end = frames.index(ped[-1, 0]) - idx + 1
            if pad_end - pad_front != seq_len:
                continue
            considered.append((frames[idx + obs - 1], ped_id, ped[:, 2:4]))
        if len(considered) > min_ped:
            out.extend(considered)
    return out


def test_targets_and_positions_match_social_gan_on_the_eth_test_file():
    root = shared("eth_ucy_sgan_splits")
    src = EthUcySource(root=root, fold="eth")
    scenes = [s for u in src.work_units("test") for s in src.load_unit("test", u)]
    ref = sgan_windows(root / "eth" / "test" / "biwi_eth.txt")
    assert len(scenes) == len(ref) > 100
    got = {s.scene_id: s for s in scenes}
    for frame, ped, xy in ref:
        s = got[f"biwi_eth/{frame:g}/{int(ped)}"].validate()
        np.testing.assert_allclose(s.origin, xy[7], atol=1e-9)
        hist = to_global_frame(s.hist[0, :, :2].astype(np.float64), s.origin, s.heading)
        fut = to_global_frame(s.fut[0].astype(np.float64), s.origin, s.heading)
        np.testing.assert_allclose(np.concatenate([hist, fut]), xy, atol=1e-4)
        assert s.hist_mask[:, -1].all() and s.hist.shape[1:] == (8, 4) and s.fut.shape[1] == 12


def test_every_fold_holds_out_its_scene():
    root = shared("eth_ucy_sgan_splits")
    held_out = {"eth": ["biwi_eth"], "hotel": ["biwi_hotel"], "univ": ["students001", "students003"],
                "zara1": ["crowds_zara01"], "zara2": ["crowds_zara02"]}
    for fold, names in held_out.items():
        src = EthUcySource(root=root, fold=fold)
        assert [f.stem for f in src.split_files("test")] == names
        assert not any(f.stem.startswith(tuple(names)) for f in src.split_files("train"))
    with pytest.raises(ValueError, match=r"data.fold='zara3' is not an ETH/UCY fold"):
        EthUcySource(root=root, fold="zara3")


@pytest.mark.parametrize("text,match", [
    ("780\t1.0\t8.46\n", r"has 3 columns, expected 4"),
    ("780\t1.0\t8.46\t3.59\n790\t1.0\t8.5\n", r"has a row that is not 4 numbers"),
    ("780\t1.0\t8.46\tnan\n", r"line 1: field 'y' holds"),
    ("780\t1.0\t8.46\t3.59\n780\t1.0\t8.5\t3.6\n", r"line 2: field 'frame' repeats frame 780"),
    ("", r"is empty"),
])
def test_malformed_files_raise_naming_file_and_line(tmp_path, text, match):
    path = tmp_path / "eth" / "test" / "bad.txt"
    path.parent.mkdir(parents=True)
    path.write_text(text)
    src = EthUcySource(root=tmp_path, fold="eth")
    with pytest.raises(InputError, match=match) as err:
        for u in src.work_units("test"):
            src.load_unit("test", u)
    assert str(path) in str(err.value)


def test_ethucy_config_end_to_end_with_data_fold(tmp_path):
    root = shared("eth_ucy_sgan_splits")
    dm = datamodule_from_config("ethucy", tmp_path / "cache", root=str(root), fold="hotel",
                                splits={"train": "test", "val": "test", "test": None, "predict": None},
                                preprocess_workers=0)
    assert dm.source.fold == "hotel" and dm.ks == [20] and dm.num_modes == 20
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader())).validate()
    assert batch.hist.shape[2:] == (8, 4) and batch.fut.shape[2] == 12
    assert all(s.startswith("biwi_hotel/") for s in batch.scene_id)
