"""The README is the user's manual and docs/ its chapters: their examples must stay true (each
check reads the page its section lives on)."""

import re
from pathlib import Path

from flexstate_service.cli import COMMANDS, build_parser
from flexstate_service.config import load_config

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DAEMON = (ROOT / "docs" / "daemon.md").read_text()        # the daemon's TOML file
LAYOUT = (ROOT / "docs" / "layout.md").read_text()        # the library example
WIRE = (ROOT / "docs" / "wire.md").read_text()            # the wire contract
# The pages that speak of the shipped models' simulator version and of old model files.
FACTS = README + "".join((ROOT / "docs" / f).read_text() for f in ("methods.md", "learning.md", "limits.md"))


def test_toml_example_loads(tmp_path):
    block = re.search(r"```toml\n(.*?)```", DAEMON, re.S).group(1)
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


def _python_block(after: str, page: str = README) -> str:
    tail = page[page.index(after):]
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
    exec(compile(_python_block("## Library", LAYOUT), "README.md", "exec"), {"__name__": "__main__"})
    out = capsys.readouterr().out
    final = [line for line in out.splitlines() if line.startswith("final:")]
    assert len(final) == 1 and final[0].split()[1] in (*MOTIONS, "unknown"), out


def test_a_value_from_the_config_file_is_named_as_its_key_not_a_flag(tmp_path, capsys):
    from flexstate.io.zoo import default_model_path
    from flexstate_service.cli import main

    toml = tmp_path / "serve.toml"
    toml.write_text(f'model = "{default_model_path("dynamic")}"\nstride = 1\nlearn = true\n')
    assert main(["serve", "--config", str(toml)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{toml}: stride = 1 with learning on" in err and f"remove stride from {toml}" in err
    assert "--stride" not in err and "--learn" not in err


def test_facts_about_the_shipped_models_agree_with_the_files():
    from flexstate.io.persist import read_header
    from flexstate.io.zoo import default_model_path
    from flexstate.sim.dataset import SCENARIOS

    versions = set(re.findall(r"simulator\s+version\s+(\d+)", FACTS))
    assert versions == {SCENARIOS["dynamic"].version}, versions     # both places speak of the dynamic model
    formats = {read_header(default_model_path(n))["format_version"] for n in ("dynamic", "static")}
    for m in re.finditer(r"format 1 or 2[^.;]*", FACTS):
        assert "shipped" not in m.group(0) or f"format {max(formats)}" in m.group(0), m.group(0)


def test_it_says_how_to_run_the_commands_after_the_first_one():
    first = README.index(".venv/bin/flexstate demo")
    after = README[first:first + 600]
    assert "source .venv/bin/activate" in after and ".venv/bin/flexstate" in after


def test_the_wire_page_agrees_with_wire_py():
    """docs/wire.md against the one source of truth: every key of wire.Keys in its table, the
    schema version and names, every status counter, and every field the message builders write."""
    from flexstate_clients import wire

    keys = wire.Keys()
    for name, key in vars(keys).items():
        if name not in ("prefix", "cam"):
            assert f"`<prefix>/<cam>/{key.rsplit('/', 1)[1]}`" in WIRE, key
    assert f"schema version `v` ({wire.VERSION})" in WIRE and wire.SCHEMA_BELIEF in WIRE
    assert wire.MSGPACK_ENCODING in WIRE
    rows = {}                           # key -> the message in its fields column, first row only
    for line in WIRE.splitlines():
        m = re.match(r"\| `<prefix>/<cam>/(\w+)` \| ", line)
        fields = " | ".join(line.split(" | ")[2:])
        if m and m.group(1) not in rows and fields.startswith("`{"):
            rows[m.group(1)] = fields.split("`")[1]
    status = [line for line in WIRE.splitlines() if line.startswith("| `<prefix>/<cam>/status` (get)")][0]
    for counter in wire.COUNTERS:
        assert counter in status, counter
    belief = wire.belief_msg(cam="c", episode="e", frame=0, seq=0, t_capture_ns=0, t_publish_ns=0,
                             missing=False, map_state=0, state_posterior=[1.0], actions=["a"],
                             log_likelihood=[0.0], posterior=[1.0], t_receive_ns=0, n_processed=1,
                             novel=False, model_id="m", unknown_reason="novel_scene")
    decision = wire.decision_msg(cam="c", episode="e", kind="final", action="a", probability=1.0,
                                 posterior={"a": 1.0}, frame=0, first_frame=0, n_processed=1,
                                 t_capture_ns=0, t_publish_ns=0, reason="end", label="a",
                                 model_id="m", unknown_reason="novel_scene")
    for what, msg in (("belief", belief), ("decision", decision)):
        fields = set(re.findall(r"\b(\w+)\??(?=[,:}])", rows[what]))
        assert set(msg) <= fields, (what, set(msg) - fields)
    episode = wire.unpack(wire.episode_msg("start", "e", 0, label="a", name="n"))
    outcome = wire.unpack(wire.outcome_msg("e", "a", 0))
    for what, msg in (("episode", episode), ("outcome", outcome)):
        fields = set(re.findall(r"\b(\w+)\??(?=[,:}])", rows[what]))
        assert set(msg) <= fields, (what, set(msg) - fields)
