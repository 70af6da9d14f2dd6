import pytest
import torch

from mfp.model.trend import TrendPatcher


@pytest.mark.parametrize(("t", "p", "s", "n"), [(20, 4, 2, 10), (5, 2, 1, 5), (7, 3, 2, 4), (2, 4, 2, 1)])
def test_patch_count_and_end_replication(t: int, p: int, s: int, n: int) -> None:
    patcher = TrendPatcher(channels=3, dim=8, seq_len=t, patch_len=p, stride=s)
    assert patcher.num_patches == n
    e = torch.randn(2, t, 3)
    windows, valid = patcher.patches(e, torch.ones(2, t, dtype=torch.bool))
    assert windows.shape == (2, n, p, 3)
    torch.testing.assert_close(windows[:, 0, : min(p, t)], e[:, : min(p, t)])
    torch.testing.assert_close(windows[:, -1, -1], e[:, -1])  # replicated current step
    for j in range(n):  # each window is a stride-spaced slice of the padded series
        padded = torch.cat([e, e[:, -1:].expand(2, patcher.pad, 3)], 1)
        torch.testing.assert_close(windows[:, j], padded[:, j * s : j * s + p])
    tokens, _ = patcher(e, torch.ones(2, t, dtype=torch.bool))
    assert tokens.shape == (2, n, 8)


def test_window_valid_iff_it_holds_an_observed_step() -> None:
    patcher = TrendPatcher(channels=1, dim=4, seq_len=20, patch_len=4, stride=2)
    mask = torch.zeros(2, 20, dtype=torch.bool)
    mask[0, 9:] = True  # observed from step 9
    _, valid = patcher.patches(torch.zeros(2, 20, 1), mask)
    starts = torch.arange(10) * 2
    assert valid[0].tolist() == (starts + 3 >= 9).tolist()
    assert not valid[1].any()


def test_window_depends_only_on_its_steps() -> None:
    patcher = TrendPatcher(channels=2, dim=8, seq_len=20, patch_len=4, stride=2)
    e = torch.randn(1, 20, 2)
    valid = torch.ones(1, 20, dtype=torch.bool)
    changed = e.clone()
    changed[:, 11] += 1.0
    a, _ = patcher(e, valid)
    b, _ = patcher(changed, valid)
    moved = (a - b).abs().amax(-1)[0] > 0
    assert moved.tolist() == [j * 2 <= 11 < j * 2 + 4 for j in range(10)]


def test_bad_patch_settings_are_rejected() -> None:
    with pytest.raises(ValueError, match="stride"):
        TrendPatcher(2, 8, seq_len=20, patch_len=4, stride=0)
