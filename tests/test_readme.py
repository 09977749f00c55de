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
    assert cfg.stride is None and cfg.ring_capacity == 512 and cfg.log_format == "json"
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


def _python_block(after: str) -> str:
    tail = README[README.index(after):]
    return re.search(r"```python\n(.*?)```", tail, re.S).group(1)


def test_the_library_example_runs_on_what_train_writes_by_default(tmp_path, monkeypatch, capsys):
    """As pasted, beside a model trained with `flexstate train`'s defaults (flex) and a video
    of its frame size: before, it called the paper method's new_filter, which flex has not."""
    import numpy as np

    from flexstate_service.cli import main
    from synth import MOTIONS, make_motion, write_video

    rng = np.random.default_rng(11)
    for action in MOTIONS:
        for i in range(3):
            write_video(tmp_path / "data" / action / f"s{i}.avi", make_motion(action, rng, 30))
    write_video(tmp_path / "fold.avi", make_motion("up", rng, 30))
    assert main(["train", str(tmp_path / "data"), "-o", str(tmp_path / "model.flexmodel")]) == 0
    capsys.readouterr()
    monkeypatch.chdir(tmp_path)
    exec(compile(_python_block("## Library"), "README.md", "exec"), {"__name__": "__main__"})
    out = capsys.readouterr().out
    final = [line for line in out.splitlines() if line.startswith("final:")]
    assert len(final) == 1 and final[0].split()[1] in (*MOTIONS, "unknown"), out


def test_a_value_from_the_config_file_is_named_as_its_key_not_a_flag(tmp_path, capsys):
    from flexstate.zoo import default_model_path
    from flexstate_service.cli import main

    toml = tmp_path / "serve.toml"
    toml.write_text(f'model = "{default_model_path("dynamic")}"\nstride = 1\nlearn = true\n')
    assert main(["serve", "--config", str(toml)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{toml}: stride = 1 with learning on" in err and f"remove stride from {toml}" in err
    assert "--stride" not in err and "--learn" not in err


def test_facts_about_the_shipped_models_agree_with_the_files():
    from flexstate.persist import read_header
    from flexstate.sim.dataset import SCENARIOS
    from flexstate.zoo import default_model_path

    versions = set(re.findall(r"simulator\s+version\s+(\d+)", README))
    assert versions == {SCENARIOS["dynamic"].version}, versions     # both places speak of the dynamic model
    formats = {read_header(default_model_path(n))["format_version"] for n in ("dynamic", "static")}
    for m in re.finditer(r"format 1 or 2[^.;]*", README):
        assert "shipped" not in m.group(0) or f"format {max(formats)}" in m.group(0), m.group(0)


def test_it_says_how_to_run_the_commands_after_the_first_one():
    first = README.index(".venv/bin/flexstate demo")
    after = README[first:first + 600]
    assert "source .venv/bin/activate" in after and ".venv/bin/flexstate" in after
