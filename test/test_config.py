"""config/*.yaml and the config dataclasses are one source of truth."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from wing_inspection.config import ConfigError, describe, load_config
from wing_inspection.io.playback import PlayerConfig, map_topic

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_player_yaml_matches_dataclass():
    cfg = load_config(PlayerConfig, CONFIG / "bag_player.yaml", "bag_player")
    assert cfg == PlayerConfig()
    assert all(describe(PlayerConfig).values())  # every parameter is documented
    assert load_config(PlayerConfig, CONFIG / "bag_player.yaml", "bag_player", rate=0).rate == 0.0


def test_unknown_parameter_is_refused(tmp_path):
    bad = tmp_path / "p.yaml"
    bad.write_text("bag_player:\n  ros__parameters:\n    speed: 2\n")
    with pytest.raises(ConfigError, match="unknown parameter.*speed"):
        load_config(PlayerConfig, bad, "bag_player")


def test_topic_mapping():
    cfg = dataclasses.replace(PlayerConfig(), namespace="/drone2")
    assert map_topic("/camera/image_raw", cfg) == "/drone2/camera/image_raw"
    cfg = dataclasses.replace(cfg, remap=("/camera/camera_info:=/cam/info",))
    assert map_topic("/camera/camera_info", cfg) == "/cam/info"
