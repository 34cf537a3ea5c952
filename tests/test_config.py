from pathlib import Path

import pytest

from camteleop.config import Config, TrackingConfig, load_config
from camteleop.errors import CamTeleopError, ConfigError


def test_defaults_match_the_paper() -> None:
    cfg = load_config()
    assert isinstance(cfg, Config)
    assert cfg.tracking.jump_max_m == 0.25
    assert cfg.tracking.marker_range_max_m == 3.0
    assert cfg.tracking.ema_alpha == 0.5
    assert cfg.tracking.depth_window_px == 5
    assert cfg.tracking.visibility_min == 0.5
    assert cfg.marker.dictionary == "DICT_4X4_50"
    assert cfg.marker.size_m == 0.20


def test_yaml_and_toml_files_and_overrides(tmp_path: Path) -> None:
    y = tmp_path / "c.yaml"
    y.write_text("tracking:\n  ema_alpha: 0.3\n  side: left\ncamera:\n  source: recorded\n  path: seq\n")
    cfg = load_config(y, overrides=["tracking.lost_after_frames=9", "marker.size_m=0.1"])
    assert cfg.tracking.ema_alpha == 0.3
    assert cfg.tracking.side == "left"
    assert cfg.tracking.lost_after_frames == 9
    assert cfg.marker.size_m == 0.1
    assert cfg.camera.path == "seq"
    t = tmp_path / "c.toml"
    t.write_text('[marker]\nmarker_id = 7\ndictionary = "DICT_5X5_100"\n')
    cfg = load_config(t)
    assert cfg.marker.marker_id == 7
    assert cfg.marker.dictionary == "DICT_5X5_100"


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("tracking.ema_alpha=1.5", "tracking.ema_alpha: 1.5 is above the maximum 1.0"),
        ("camera.source=kinect", "camera.source: 'kinect' is not allowed; choose one of"),
        ("tracking.nonsense=1", "tracking: unknown field(s) ['nonsense']"),
        ("nosection.x=1", "config: unknown field(s) ['nosection']"),
        ("tracking.lost_after_frames=many", "tracking.lost_after_frames: expected an integer"),
        ("tracking.run_hands=7", "tracking.run_hands: expected true or false"),
        ("gestures.stable_frames=0", "gestures.stable_frames: 0 is below the minimum 1"),
        ("noequals", "must look like section.field=value"),
    ],
)
def test_bad_values_name_the_field_and_what_is_allowed(override: str, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override])
    assert needle in str(info.value)
    assert isinstance(info.value, CamTeleopError)


def test_malformed_and_missing_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking: [unclosed\n")
    with pytest.raises(ConfigError, match="malformed"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping at the top level"):
        load_config(listy)
    ext = tmp_path / "c.json"
    ext.write_text("{}")
    with pytest.raises(ConfigError, match="unknown extension"):
        load_config(ext)


def test_direct_construction_is_validated() -> None:
    with pytest.raises(ConfigError, match="wrist_source"):
        TrackingConfig(wrist_source="elbow")
    assert TrackingConfig(ema_alpha=1).ema_alpha == 1.0
