"""ServiceConfig: TOML first, then flags; every bad value named in the error."""

from __future__ import annotations

import pytest

from flexstate.errors import ConfigError
from flexstate_service.config import ServiceConfig, load_config, parse_source


def test_toml_then_flags(tmp_path) -> None:
    path = tmp_path / "serve.toml"
    path.write_text('source = "file:clip.avi"\nstride = 3\ncam = "left"\npace = "2x"\n'
                    'frame_shape = [128, 96]\n[zenoh]\nmode = "client"\nconnect = ["tcp/10.0.0.5:7447"]\n')
    cfg = load_config(path, stride=1, cam=None, batch=8)
    assert cfg.stride == 1 and cfg.cam == "left" and cfg.batch == 8   # flag wins, None does not
    assert cfg.pace == 2.0 and cfg.frame_shape == (128, 96)
    assert cfg.zenoh_mode == "client" and cfg.zenoh_connect == ("tcp/10.0.0.5:7447",)
    assert cfg.source_spec.kind == "file" and cfg.episode_mode == "source"
    assert load_config(None).episode_mode == "control"


def test_serve_table_is_accepted(tmp_path) -> None:
    path = tmp_path / "serve.toml"
    path.write_text('[serve]\nstride = 4\nepisodes = "motion"\n')
    cfg = load_config(path)
    assert cfg.stride == 4 and cfg.episode_mode == "motion"


@pytest.mark.parametrize("text, needle", [
    ("strid = 3", "strid"),
    ("stride = 0", "stride=0"),
    ('pace = "fast"', "pace"),
    ('frame_shape = "big"', "frame_shape"),
    ('source = "usb"', "source"),
    ('cam = "a/b"', "cam"),
    ('episodes = "sometimes"', "episodes"),
    ("motion_threshold = 1.0\nstill_threshold = 2.0", "motion_threshold"),
    ("[zenoh]\nport = 1", "zenoh.port"),
    ("stride = [", "not valid TOML"),
    ('busy_poll = "yes"', "busy_poll"),
])
def test_bad_values_are_named(tmp_path, text: str, needle: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[")):
        load_config(path)


def test_missing_file_and_source_forms() -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config("/nonexistent/serve.toml")
    assert parse_source("camera:0").target == 0
    assert parse_source("camera:rtsp://h/x").target == "rtsp://h/x"
    assert parse_source("file:/a:b.avi").target == "/a:b.avi"
    with pytest.raises(ConfigError):
        ServiceConfig(source="file:")
