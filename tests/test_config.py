"""The config tree and its schema (mfp/config.py): every experiment and group option composes
into a config a run accepts, typos and bad values fail at start naming the key, and the
defaults live once."""

import inspect
from pathlib import Path

import pytest
import torch
import yaml
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from mfp.build import CONF_DIR, build_datamodule, build_net, compose_config
from mfp.config import ConfigError, validate
from mfp.data.batch import collate_scenes
from mfp.model.network import MFPNet

EXPERIMENTS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))
GROUPS = {
    group: sorted(p.stem for p in (Path(CONF_DIR) / group).glob("*.yaml"))
    for group in ("model", "model/filter", "model/attention", "model/loss", "trainer", "logger",
                  "callbacks", "data")
}
MODEL_GROUPS = ("model", "model/filter", "model/attention")


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes(name):
    cfg = compose_config([f"+experiment={name}"])
    assert cfg.run_name == {"full": "mfp"}.get(name, name)  # full: the default's own row name
    assert cfg.tags and cfg.model._target_


@pytest.mark.parametrize("group,option", [(g, o) for g, opts in GROUPS.items() for o in opts])
def test_every_group_option_composes_into_a_valid_config(group, option):
    model = group in MODEL_GROUPS
    small = ["data.source.num_scenes.val=2"] if model else []  # two synthetic scenes to predict
    cfg = compose_config([f"{group}={option}", *small])  # validates: shipped values in range
    if model:  # and a model option predicts K modes over T_f for the data
        datamodule = build_datamodule(cfg)
        net = build_net(cfg, datamodule).eval()
        with torch.no_grad():
            traj = net(collate_scenes(datamodule.source.load_unit("val", 0)[:2]))["traj"]
        assert traj.shape == (2, datamodule.num_modes, datamodule.timing.t_fut, 2)


def test_table_rows_change_exactly_what_they_say():
    full = compose_config([])
    assert full.model.net.filter == "moe" and full.model.net.trend
    assert compose_config(["+experiment=full"]).model == full.model  # the sweepable full model
    assert full.model.net.temporal_attention == "selective" == full.model.net.spatial_attention
    assert compose_config(["+experiment=ablation_filter"]).model.net.filter == "none"
    assert compose_config(["+experiment=ablation_trend"]).model.net.trend is False
    assert compose_config(["+experiment=ablation_tsam"]).model.net.temporal_attention == "dense"
    ssam = compose_config(["+experiment=ablation_ssam"]).model.net
    assert ssam.spatial_attention == "dense" and ssam.temporal_attention == "selective"
    assert compose_config(["+experiment=ablation_patch_loss"]).model.loss.gamma == 0
    for mode in ("dense", "sparse", "weighted"):
        net = compose_config([f"+experiment=attention_{mode}"]).model.net
        assert net.temporal_attention == mode == net.spatial_attention


def test_experiment_composes_with_another_data_choice():
    cfg = compose_config(["+experiment=ablation_tsam", "data=av1_real"])
    assert cfg.model.net.temporal_attention == "dense" and "argoverse" in cfg.data.source._target_
    cfg = compose_config(["+experiment=synthetic_nuscenes", "model/attention=dense"])
    assert cfg.model.net.spatial_attention == "dense" and cfg.data.source.preset == "nuscenes"


def test_mistyped_key_fails_naming_it():
    with pytest.raises((ConfigCompositionException, ConfigKeyError), match="hiden"):
        compose_config(["model.net.hiden=32"])


def test_bad_value_fails_naming_the_key():
    with pytest.raises((ConfigCompositionException, ValidationError)) as err:
        compose_config(["model.net.temporal_attention=fancy"])
    assert "temporal_attention" in str(err.value) or "fancy" in str(err.value)
    with pytest.raises((ConfigCompositionException, ValidationError)):
        compose_config(["model.net.hidden=wide"])
    with pytest.raises((ConfigCompositionException, ValidationError)):
        compose_config(["task=fly"])


@pytest.fixture(scope="module")
def default_cfg():
    return compose_config([])


def with_value(cfg, override: str):
    key, value = override.split("=", 1)
    cfg = cfg.copy()
    OmegaConf.update(cfg, key, yaml.safe_load(value), force_add=True)
    return cfg


@pytest.mark.parametrize("override", [
    "trainer.max_epochs=-1", "trainer.max_epochs=0", "data.batch_size=0",
    "data.eval_batch_size=-4", "data.num_workers=-1", "seed=-1", "seed=4294967296",
    "model.lr=0", "model.lr=-0.1", "model.warmup_ratio=1.0", "model.min_lr_ratio=1.5",
    "model.net.dropout=1.0", "model.net.heads=0", "model.net.patch_len=0",
    "model.net.in_features=1", "eval.corruption.outlier_rate=1.5",
    "eval.corruption.noise_std=-1", "plot.num_scenes=0", "trainer.gradient_clip_val=-1",
    "data.augment_mirror=1.5", "model.loss.label_smoothing=1.0",
])
def test_an_out_of_range_value_is_refused_naming_it(default_cfg, override):
    with pytest.raises(ConfigError, match=override.replace(".", r"\.")):
        validate(with_value(default_cfg, override))


@pytest.mark.parametrize("override", [
    "model.net.dropout=0.0", "model.min_lr_ratio=1.0", "model.warmup_ratio=0.0", "seed=0",
    "trainer.gradient_clip_val=null", "data.eval_batch_size=null", "model.net.social_layers=0",
    "eval.corruption.outlier_rate=1.0", "trainer.max_epochs=1", "data.augment_mirror=1.0",
])
def test_values_at_the_edge_of_their_range_are_accepted(default_cfg, override):
    validate(with_value(default_cfg, override))


def test_compose_config_refuses_an_out_of_range_override():
    with pytest.raises(ConfigError, match=r"data\.batch_size=0"):
        compose_config(["data.batch_size=0"])


def test_relations_between_keys_are_checked(default_cfg):
    with pytest.raises(ConfigError, match="data.num_modes=3 is smaller than the largest"):
        validate(with_value(default_cfg, "data.num_modes=3"))
    with pytest.raises(ConfigError, match="divisible by model.net.heads=4"):
        validate(with_value(default_cfg, "model.net.hidden=30"))
    with pytest.raises(ConfigError, match="min_epochs=3 exceeds trainer.max_epochs=2"):
        validate(with_value(with_value(default_cfg, "trainer.min_epochs=3"),
                            "trainer.max_epochs=2"))


def test_every_bad_value_is_listed_at_once(default_cfg):
    cfg = default_cfg.copy()
    cfg.data.batch_size, cfg.trainer.max_epochs = 0, -1
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    assert "data.batch_size=0" in str(err.value) and "trainer.max_epochs=-1" in str(err.value)


def test_the_default_config_builds_the_network_mfpnet_defaults_to():
    """conf/model/mfp.yaml and MFPNet's keyword defaults are the same network, so the library
    and the command line cannot drift apart (T_h, T_f, K and dt come from the data)."""
    net_cfg = OmegaConf.to_container(compose_config([]).model.net, resolve=True,
                                     enum_to_str=True)
    params = inspect.signature(MFPNet.__init__).parameters
    from_data = {"self", "t_h", "t_f", "num_modes", "dt"}
    assert set(net_cfg) - {"_target_"} == set(params) - from_data
    assert {k: params[k].default for k in net_cfg if k != "_target_"} == \
        {k: v for k, v in net_cfg.items() if k != "_target_"}


def test_wandb_is_offline_by_default():
    assert compose_config(["logger=wandb"]).logger.wandb.offline is True


def test_extra_targets_settings_are_checked_once_switched_on():
    compose_config(["+data/extra_targets=all", "data.extra_targets.max_per_scene=null"])
    with pytest.raises(ConfigError, match=r"data\.extra_targets\.max_per_scene=0"):
        compose_config(["+data/extra_targets=all", "data.extra_targets.max_per_scene=0"])
