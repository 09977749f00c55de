"""On-line learning's promises that no other test checks, on the daemon's learner without the daemon
(real model files, real wire messages, the learner's own thread, a real refit child process):
a batch written after ``write_s`` seconds and at stop; numbered versions pruned to the last
``keep`` with the start model never pruned and the refused ones to the last 3; a served refit's
version with its gate and lineage in ``flexstate info``; going back to a version as the docs say
(the learnt file's content kept as a version first); a stop with a refit due marks it pending
within the learner's bound, and the next start refits first."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from daemon_helpers import wait_until
from synthetic import recorded, train_tiny_model

from flexstate.io.persist import load_model, save_model
from flexstate_clients import wire
from flexstate_service.learner import Learner, Versions
from flexstate_service.logs import LOGGER
from synth import ellipse_sequence

ROOT = Path(__file__).resolve().parents[2]



def _wait(pred, timeout: float = 30.0) -> None:
    wait_until(pred, timeout, "the learner")


def _tell(learner: Learner, model, episode: str, action: str, seed: int) -> None:
    learner.episode_opened(episode)
    learner.episode_closed(episode, recorded(model, ellipse_sequence(action, 40, seed=seed)))
    learner.offer_wire(wire.pack({"v": 1, "episode": episode, "label": action}))


def _info(path: Path) -> tuple[dict, str]:
    run = [sys.executable, "-m", "flexstate_service.cli", "info", str(path)]
    doc = json.loads(subprocess.run([*run, "--json"], capture_output=True, text=True, check=True).stdout)
    return doc, subprocess.run(run, capture_output=True, text=True, check=True).stdout


def test_a_batch_is_written_after_write_s_seconds_and_what_is_left_at_stop(tmp_path) -> None:
    now = [0.0]
    model = train_tiny_model()
    out = tmp_path / "learnt.flexmodel"
    learner = Learner(model, learn_to=out, refit_every=0, write_every=100, write_s=5.0, clock=lambda: now[0])
    learner.start()
    for i in range(3):
        _tell(learner, model, f"a{i}", ("widen", "heighten")[i % 2], seed=500 + i)
    _wait(lambda: learner.status()["learnt"] == 3)
    time.sleep(0.3)                                  # the learner thread loops: no batch due yet
    assert learner.status()["written"] == 0 and not out.exists()
    now[0] += 5.0                                    # write_s after the first unwritten outcome
    _wait(lambda: learner.status()["written"] == 1)
    assert learner.status()["unwritten"] == 0
    assert load_model(out).training.counts(online_only=True) == {"heighten": 1, "widen": 2}
    _tell(learner, model, "b", "heighten", seed=510)  # one more, neither K nor T reached: written at stop
    _wait(lambda: learner.status()["learnt"] == 4)
    assert learner.status()["written"] == 1
    learner.stop()
    assert learner.status()["written"] == 2
    assert load_model(out).training.counts(online_only=True) == {"heighten": 2, "widen": 2}


def test_versions_keep_the_last_n_never_the_start_model_and_the_last_three_refused(tmp_path) -> None:
    model = train_tiny_model()
    path = tmp_path / "m.flexmodel"
    save_model(model, path)
    st = path.stat()
    v = Versions(path, keep=2, keep_refused=3, pinned=(st.st_dev, st.st_ino))
    assert v.preserve() == v.folder / "v0001.flexmodel"       # the start model, before its first replacement
    assert v.preserve() is None                                # a version already is that file
    for _ in range(4):
        save_model(model, path)                                # replaced (a new file, renamed over)
        v.add(v.next_number())
    assert [n for n, _ in v.numbered("v")] == [1, 4, 5]        # the last 2, and the pinned start model
    for _ in range(5):
        v.refused(model)
    assert [n for n, _ in v.numbered("refused-")] == [8, 9, 10]
    info, _ = _info(path)
    assert [(x["version"], x["refused"]) for x in info["versions"]] == [
        (1, False), (4, False), (5, False), (8, True), (9, True), (10, True)]


def test_a_served_refit_is_a_version_with_its_gate_and_lineage_and_going_back_keeps_the_learnt_file(
        tmp_path) -> None:
    """--model F --learn-to F: F's first content becomes v0001; a refit the gate passes is the
    next version, its verdict and lineage in info. Then the way back docs/learning.md gives
    (serve --model F.versions/v0001.flexmodel --learn-to F): F's learnt content is kept as a
    version before it is replaced, and v0001 is untouched."""
    model = train_tiny_model()
    path = tmp_path / "m.flexmodel"
    save_model(model, path)
    start_id = load_model(path).model_id
    learner = Learner(load_model(path), learn_to=path, model_path=path, refit_every=2, write_every=1)
    learner.start()
    _tell(learner, model, "r0", "widen", seed=600)
    _tell(learner, model, "r1", "heighten", seed=601)
    _wait(lambda: (lambda s: s["refits"] + s["refits_refused"] + s["refit_failures"] + s["refits_skipped"])(
        learner.status()) >= 1, timeout=60)
    st = learner.status()
    learner.stop()
    assert st["refits"] == 1 and st["refits_refused"] == 0, st
    assert st["last_gate"]["passed"] and st["last_gate"]["n_trusted"] == 8, st["last_gate"]
    refitted = st["learnt_model_id"]
    info, text = _info(path)
    versions = {x["version"]: x for x in info["versions"] if not x["refused"]}
    assert load_model(versions[1]["path"]).model_id == start_id
    last = max(versions)
    assert info["version"] == last and versions[last]["model_id"] == refitted != start_id
    assert versions[last]["gate"]["passed"] and versions[last]["gate"]["learnt_from"] == versions[last]["learnt_from"]
    assert versions[last]["learnt_from"] in info["lineage"] and f"version {last}" in text
    assert re.search(rf"version {last}\s*: .*learnt from \w+, \d+ refits; passed", text), text

    # The way back: serve version 1 again, learning to the same file.
    learnt_ino = path.stat().st_ino
    back = versions[1]["path"]
    learner = Learner(load_model(back), learn_to=path, model_path=back, refit_every=0, write_every=1)
    learner.start()
    _tell(learner, model, "g0", "widen", seed=610)
    _wait(lambda: learner.status()["written"] == 1)
    learner.stop()
    assert load_model(back).model_id == start_id                         # untouched
    assert load_model(path).training.counts(online_only=True) == {"widen": 1}
    kept = [p for _, p in Versions(path).numbered("v") if p.stat().st_ino == learnt_ino]
    assert kept and load_model(kept[0]).model_id == refitted            # the learnt file, kept before replaced


def test_a_stop_with_a_refit_due_marks_it_pending_within_its_bound_and_the_next_start_refits_first(
        tmp_path) -> None:
    model = train_tiny_model()
    out = tmp_path / "learnt.flexmodel"
    learner = Learner(model, learn_to=out, refit_every=2, write_every=100, write_s=3600.0)
    learner.start()
    _tell(learner, model, "p0", "widen", seed=700)
    _tell(learner, model, "p1", "heighten", seed=701)
    t0 = time.monotonic()
    learner.stop()                  # the refit is due or just started: either way not waited for
    assert time.monotonic() - t0 < 6.0
    left = load_model(out)
    assert left.meta.get("refit_pending") is True and left.model_id == learner.status()["learnt_model_id"]
    assert left.training.counts(online_only=True) == {"heighten": 1, "widen": 1}
    again = Learner(left, learn_to=out, model_path=out, refit_every=2)
    assert again.status()["refit_pending"] and again.status()["since_refit"] == 2      # due before any outcome
    again.start()
    _wait(lambda: again.status()["refits"] + again.status()["refits_refused"] == 1, timeout=60)
    _wait(lambda: again.status()["unwritten"] == 0)
    again.stop()
    assert again.status()["outcomes"] == 0
    assert "refit_pending" not in load_model(out).meta


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_refused_refit_is_a_warning_with_both_estimates_kept_aside_and_never_served(tmp_path) -> None:
    model = train_tiny_model()
    out = tmp_path / "learnt.flexmodel"
    lines, log = _Lines(), logging.getLogger(LOGGER)
    log.addHandler(lines)
    level = log.level
    log.setLevel(logging.INFO)
    try:
        learner = Learner(model, learn_to=out, refit_every=8)
        learner.start()
        for k in range(8):                     # swapped labels: each the other action
            action = ("widen", "heighten")[k % 2]
            learner.episode_opened(f"s{k}")
            learner.episode_closed(f"s{k}", recorded(model, ellipse_sequence(action, 40, seed=9000 + k)))
            learner.offer_wire(wire.pack({"v": 1, "episode": f"s{k}", "label": ("heighten", "widen")[k % 2]}))
        _wait(lambda: (lambda s: s["refits"] + s["refits_refused"] + s["refit_failures"])(learner.status()) >= 1,
              timeout=60)
        _wait(lambda: learner.status()["unwritten"] == 0)
        st = learner.status()
        learner.stop()
    finally:
        log.removeHandler(lines)
        log.setLevel(level)
    assert st["refits_refused"] == 1 and st["refits"] == 0 and st["suspect"] == 8, st
    refused = [r for r in lines.records if r.getMessage() == "refit_refused"]
    assert len(refused) == 1 and refused[0].levelno == logging.WARNING
    f = refused[0].fields
    assert f["current"] > f["candidate"] and f["n_suspect"] == 8 and f["kept_aside"], f
    assert load_model(f["kept_aside"]).model_id == f["candidate_id"] != model.model_id
    served = learner.take_model()                      # what the pipeline would serve next: never the refit
    assert st["learnt_model_id"] != f["candidate_id"] and (served is None or served[1] != f["candidate_id"])
    written = load_model(out)
    assert written.model_id == model.model_id and written.meta["refits_refused"] == 1


def test_the_readme_says_how_to_go_back_to_a_version() -> None:
    readme = (ROOT / "README.md").read_text()
    assert re.search(r"flexstate serve --model \S+\.versions/v\d+\.flexmodel", readme)
    assert "docs/learning.md#versions-and-the-way-back" in readme
    assert os.path.exists(ROOT / "docs" / "learning.md")
