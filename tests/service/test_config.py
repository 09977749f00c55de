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
    # Each of these passed before and failed later, in the middle of serving.
    ('seed = "x"', "seed='x'"),
    ("seed = -1", "seed=-1"),
    ("seed = 9223372036854775808", "seed="),
    ("seed = true", "seed=True"),
    ('batch = "8"', "batch='8'"),
    ("ring_capacity = 100000000", "ring_capacity"),
    ("stride = 1.5", "stride=1.5"),
    ("loop = true", "loop=True"),
    ('fps = "30"', "fps='30'"),
    ("fps = nan", "fps=nan"),
    ("pace = [2]", "pace"),
    ("frame_shape = [true, 64]", "frame_shape"),
    ('motion_threshold = "high"', "motion_threshold='high'"),
    ("still_frames = 2.0", "still_frames=2.0"),
    ("retry_max_s = inf", "retry_max_s=inf"),
    ("decision_history = 0", "decision_history=0"),
    ("model = 3", "model=3"),
    ("source = 1", "source=1"),
    ("cam = 7", "cam=7"),
    ("log_level = 1", "log_level=1"),
    ("[zenoh]\nconnect = \"tcp/h:1\"", "zenoh_connect"),
    ("[zenoh]\nmode = 5", "zenoh_mode=5"),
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


def test_a_typo_in_the_zenoh_table_lists_the_zenoh_keys(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:7447"]\nconect = ["tcp/h:1"]\n')
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert "zenoh.conect" in msg and "known in [zenoh]: config, connect, listen, mode" in msg
    assert "batch" not in msg    # not the top-level keys


def test_flag_values_are_checked_like_the_files(tmp_path) -> None:
    with pytest.raises(ConfigError, match="seed=-1"):
        load_config(None, seed=-1)
    assert load_config(None, seed=0).seed == 0


def test_paths_in_a_config_file_are_relative_to_its_folder(tmp_path, monkeypatch) -> None:
    folder = tmp_path / "conf"
    folder.mkdir()
    path = folder / "serve.toml"
    path.write_text('model = "m.flexmodel"\nsource = "file:clips/a.avi"\n[zenoh]\nconfig = "z.json5"\n')
    monkeypatch.chdir(tmp_path)
    cfg = load_config(path)
    assert cfg.model == str(folder / "m.flexmodel")
    assert cfg.source == f"file:{folder / 'clips' / 'a.avi'}"
    assert cfg.zenoh_config == str(folder / "z.json5")
    # Absolute paths stay, and a flag is relative to where the command runs.
    path.write_text(f'model = "{tmp_path / "abs.flexmodel"}"\n')
    assert load_config(path).model == str(tmp_path / "abs.flexmodel")
    assert load_config(path, model="here.flexmodel").model == "here.flexmodel"


def test_learning_keys_from_toml_and_flags(tmp_path) -> None:
    path = tmp_path / "serve.toml"
    path.write_text('learn_to = "out/learnt.flexmodel"\nlearn_actions = ["success", "failure"]\nrefit_every = 5\n')
    cfg = load_config(path)
    assert cfg.learn is True                                   # learn_to implies learn
    assert cfg.learn_to == str(tmp_path / "out" / "learnt.flexmodel")   # beside the file
    assert cfg.learn_actions == ("success", "failure") and cfg.refit_every == 5
    assert load_config(None, learn_actions="a, b").learn_actions == ("a", "b")
    assert load_config(None).learn is False and load_config(None).refit_every == 10


@pytest.mark.parametrize("text, needle", [
    ("refit_every = -1", "refit_every=-1"),
    ('refit_every = "often"', "refit_every"),
    ("learn = 1", "learn=1"),
    ("learn_actions = []", "learn_actions"),
    ('learn_actions = [""]', "learn_actions"),
    ("learn_keep = 0", "learn_keep=0"),
    ("learn_keep_mb = 0", "learn_keep_mb"),
    ("outcome_wait_s = 0", "outcome_wait_s"),
])
def test_bad_learning_values_are_named(tmp_path, text: str, needle: str) -> None:
    path = tmp_path / "serve.toml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError, match=needle):
        load_config(path)


def test_several_cameras_from_toml_list_string_or_flag(tmp_path) -> None:
    p = tmp_path / "multi.toml"
    p.write_text('cam = ["cam0", "left"]\n')
    cfg = load_config(p)
    assert cfg.cams == ("cam0", "left") and cfg.cam == "cam0,left"   # status.config shows the string
    p.write_text('cam = "cam0,left,right"\n')
    assert load_config(p).cams == ("cam0", "left", "right")
    assert load_config(p, cam="solo").cams == ("solo",)              # the flag wins, as for every key
    assert ServiceConfig().cams == ("cam0",)


@pytest.mark.parametrize("kw, needle", [
    (dict(cam="a,a"), "names a camera twice"),
    (dict(cam="a,,b"), "non-empty"),
    (dict(cam="a,b/c"), "one key chunk"),
    (dict(cam=[]), "non-empty list of ids"),
    (dict(cam=["a", 3]), "non-empty list of ids"),
    (dict(cam=",".join(f"c{i}" for i in range(65))), "at most 64"),
    (dict(cam="a,b", source="file:clip.avi"), "several cameras need source 'zenoh'"),
    (dict(cam="a,b", source="camera:0"), "several cameras need source 'zenoh'"),
    (dict(cam="a,b", learn=True), "on-line learning"),
    (dict(cam="a,b", learn_to="x.flexmodel"), "on-line learning"),
])
def test_bad_camera_lists_are_named(kw, needle: str) -> None:
    with pytest.raises(ConfigError, match="cam=") as info:
        ServiceConfig(**kw)
    assert needle in str(info.value)
