from __future__ import annotations

import pytest

from collectors.collection.bicycle import BicycleCollectConfig
from lfbl_data.config import ConfigError, describe, load_config, to_toml
from tests.helpers import run_cli


def test_overrides_layer_over_file_and_defaults(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("episodes = 3\n[plant]\nl_r = 2.0\n")
    config = load_config(BicycleCollectConfig, path, ["plant.drag=0.1", "exploration.input_noise=[0.1, 0.2]"])
    assert config.episodes == 3
    assert config.plant.l_r == 2.0 and config.plant.drag == 0.1
    assert config.model.l_r == 0.5  # untouched nested defaults survive a partial table
    assert config.exploration.input_noise == (0.1, 0.2)


def test_toml_round_trip(tmp_path):
    config = load_config(BicycleCollectConfig, overrides=["model.drag=0.3", "seed=9"])
    path = tmp_path / "again.toml"
    path.write_text(to_toml(config))
    assert load_config(BicycleCollectConfig, path) == config


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["plant.lr=1.0"], "unknown config key 'plant.lr'"),
        (["episodes=2.5"], "'episodes' needs a whole number"),
        (["plant.l_r=-1"], "plant.l_r' must be > 0"),
        (["plant=3"], "'plant' is a table"),
        (["episodes"], "not of the form key=value"),
    ],
)
def test_bad_settings_name_the_problem(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(BicycleCollectConfig, overrides=overrides)


def test_malformed_toml_is_one_clear_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("episodes = = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(BicycleCollectConfig, path)


def test_help_lists_every_setting_with_its_doc():
    lines = "\n".join(describe(BicycleCollectConfig()))
    assert "model.l_r = 0.5  distance from the centre of gravity" in lines
    assert "exploration.input_noise = [0.0, 0.0]" in lines


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--set", "plant.lr=1.0"), "unknown config key 'plant.lr'"),
        (("--config", "missing.toml"), "config file 'missing.toml' does not exist"),
    ],
)
def test_cli_bad_config_is_one_error_line(tmp_path, args, message):
    result = run_cli("collectors.cli", "bicycle", "--out", str(tmp_path / "x.mcap"), *args)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"lfbl-collect: error: {result.stderr.split('error: ')[1].strip()}"
    ]
    assert message in result.stderr and "Traceback" not in result.stderr
