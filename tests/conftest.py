"""Shared fixtures: small synthetic sources, temporary cache roots, a real tiny checkpoint."""

import json
import os
import shutil

import pytest
from sample_run import AV1_SAMPLE, AV1_SAMPLE_IDS, SampleRun, mfp_run

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MPLBACKEND", "Agg")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs one worker per core: one thread each (and in the runs they start), as
    # OpenMP threads that outnumber the cores spin against each other
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


@pytest.fixture
def small_source():
    from mfp.data.sources.synthetic import SyntheticSource

    return SyntheticSource(num_scenes={"train": 300, "val": 64, "test": 64}, seed=7, chunk_size=128)



# ----------------------------------------------------------------------------- a real checkpoint
@pytest.fixture(scope="session")
def av1_sample_run(tmp_path_factory) -> SampleRun:
    if not AV1_SAMPLE.exists():
        pytest.skip(f"{AV1_SAMPLE} is absent: the real sample lives in ../shared/data beside the "
                    "clone (CI lays it there)")
    tmp = tmp_path_factory.mktemp("av1_sample")
    root = tmp / "csvs"
    root.mkdir()
    for i in AV1_SAMPLE_IDS:
        shutil.copy2(AV1_SAMPLE / "data" / f"{i}.csv", root / f"{i}.csv")
    split = tmp / "split.json"
    ids = list(AV1_SAMPLE_IDS)
    split.write_text(json.dumps({"train": ids[:3], "val": ids[3:], "test": ids}))
    run = SampleRun(tmp=tmp, root=root, split_file=split,
                    ckpt=tmp / "train" / "checkpoints" / "last.ckpt")
    mfp_run([*run.overrides(), "trainer.max_epochs=1", f"hydra.run.dir={tmp / 'train'}"], cwd=tmp)
    return run
