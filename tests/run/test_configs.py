"""Every experiment and every group option composes; typos and bad values fail at start."""

from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigKeyError, ValidationError

from mfp.build import CONF_DIR

EXPERIMENTS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))
GROUPS = {
    group: sorted(p.stem for p in (Path(CONF_DIR) / group).glob("*.yaml"))
    for group in ("model", "model/filter", "model/attention", "model/loss", "trainer", "logger",
                  "callbacks", "data")
}


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes(compose_cfg, name):
    cfg = compose_cfg([f"+experiment={name}"])
    assert cfg.run_name == {"full": "mfp"}.get(name, name)  # full: the default's own row name
    assert cfg.tags and cfg.model._target_


@pytest.mark.parametrize("group,option", [(g, o) for g, opts in GROUPS.items() for o in opts])
def test_every_group_option_composes(compose_cfg, group, option):
    cfg = compose_cfg([f"{group}={option}"], tiny_settings=group not in ("logger", "callbacks"))
    assert cfg is not None


def test_table_rows_change_exactly_what_they_say(compose_cfg):
    full = compose_cfg([])
    assert full.model.net.filter == "moe" and full.model.net.trend
    assert compose_cfg(["+experiment=full"]).model == full.model  # the sweepable full model
    assert full.model.net.temporal_attention == "selective" == full.model.net.spatial_attention
    assert compose_cfg(["+experiment=ablation_filter"]).model.net.filter == "none"
    assert compose_cfg(["+experiment=ablation_trend"]).model.net.trend is False
    assert compose_cfg(["+experiment=ablation_tsam"]).model.net.temporal_attention == "dense"
    ssam = compose_cfg(["+experiment=ablation_ssam"]).model.net
    assert ssam.spatial_attention == "dense" and ssam.temporal_attention == "selective"
    assert compose_cfg(["+experiment=ablation_patch_loss"]).model.loss.gamma == 0
    for mode in ("dense", "sparse", "weighted"):
        net = compose_cfg([f"+experiment=attention_{mode}"]).model.net
        assert net.temporal_attention == mode == net.spatial_attention


def test_experiment_composes_with_another_data_choice(compose_cfg):
    cfg = compose_cfg(["+experiment=ablation_tsam", "data=av1_real"])
    assert cfg.model.net.temporal_attention == "dense" and "argoverse" in cfg.data.source._target_
    cfg = compose_cfg(["+experiment=synthetic_nuscenes", "model/attention=dense"])
    assert cfg.model.net.spatial_attention == "dense" and cfg.data.source.preset == "nuscenes"


def test_mistyped_key_fails_naming_it(compose_cfg):
    with pytest.raises((ConfigCompositionException, ConfigKeyError), match="hiden"):
        compose_cfg(["model.net.hiden=32"])


def test_bad_value_fails_naming_the_key(compose_cfg):
    with pytest.raises((ConfigCompositionException, ValidationError)) as err:
        compose_cfg(["model.net.temporal_attention=fancy"])
    assert "temporal_attention" in str(err.value) or "fancy" in str(err.value)
    with pytest.raises((ConfigCompositionException, ValidationError)):
        compose_cfg(["model.net.hidden=wide"])
    with pytest.raises((ConfigCompositionException, ValidationError)):
        compose_cfg(["task=fly"])


def test_wandb_is_offline_by_default(compose_cfg):
    cfg = compose_cfg(["logger=wandb"], tiny_settings=False)
    assert cfg.logger.wandb.offline is True
