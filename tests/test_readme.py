"""The README is the user's manual: its examples must stay true."""

import re
from pathlib import Path

from flexstate_service.cli import COMMANDS, build_parser
from flexstate_service.config import load_config

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_toml_example_loads(tmp_path):
    block = re.search(r"```toml\n(.*?)```", README, re.S).group(1)
    path = tmp_path / "serve.toml"
    path.write_text(block)
    cfg = load_config(path)
    assert cfg.stride == 1 and cfg.ring_capacity == 512 and cfg.log_format == "json"
    assert cfg.zenoh_listen == ("tcp/0.0.0.0:7447",)


def test_every_command_is_documented_and_exists():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == set(COMMANDS)
    for name in COMMANDS:
        assert f"flexstate {name}" in README, name


def test_the_two_commands_are_there():
    assert "pip install -e '.[dev,fast]' && .venv/bin/flexstate demo" in README
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    test_cmd = ".venv/bin/python -m pytest -q"
    assert test_cmd in README and test_cmd in ci
