"""``serve`` builds the daemon's zenoh.Config at the edge (serve.zenoh_session_config): the
TOML file's [zenoh] table, the standard Zenoh flags over it, the loopback default."""

from __future__ import annotations

import argparse
import json

import pytest

from flexstate.errors import ConfigError
from flexstate_clients.zenoh_args import DEFAULT_ENDPOINT
from flexstate_service.config import ServiceConfig
from flexstate_service.serve import _with_zenoh_flags, add_arguments, zenoh_session_config


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def _endpoints(conf, what: str) -> list[str]:
    return json.loads(conf.get_json(f"{what}/endpoints"))


def test_default_listens_on_loopback() -> None:
    conf = zenoh_session_config(ServiceConfig(), _args())
    assert _endpoints(conf, "listen") == [DEFAULT_ENDPOINT]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_flags_override_the_files_zenoh_table() -> None:
    cfg = ServiceConfig(zenoh_mode="peer", zenoh_listen=("tcp/127.0.0.1:7001",))
    assert _endpoints(zenoh_session_config(cfg, _args()), "listen") == ["tcp/127.0.0.1:7001"]
    args = _args("--listen", "tcp/127.0.0.1:7002", "--mode", "client", "-e", "tcp/127.0.0.1:7003")
    folded = _with_zenoh_flags(cfg, args)
    assert folded.zenoh_listen == ("tcp/127.0.0.1:7002",) and folded.zenoh_mode == "client"
    conf = zenoh_session_config(folded, args)
    assert json.loads(conf.get_json("mode")) == "client"
    assert _endpoints(conf, "connect") == ["tcp/127.0.0.1:7003"]


def test_a_bad_cfg_entry_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="--cfg"):
        zenoh_session_config(ServiceConfig(), _args("--cfg", "mode:not-json5{"))


def test_a_zenoh_config_file_flag_reaches_the_config(tmp_path) -> None:
    """--zenoh-config is a Zenoh flag, not a TOML key: it goes through the [zenoh] fields."""
    from flexstate_service.config import load_config
    from flexstate_service.serve import _flag_values

    zc = tmp_path / "z.json5"
    zc.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:7011"]}, scouting: {multicast: {enabled: false}}}')
    args = _args("--zenoh-config", str(zc))
    cfg = _with_zenoh_flags(load_config(None, **_flag_values(args)), args)
    assert cfg.zenoh_config == str(zc)
    assert _endpoints(zenoh_session_config(cfg, args), "listen") == ["tcp/127.0.0.1:7011"]
