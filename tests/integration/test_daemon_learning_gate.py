"""On-line learning that never makes the model worse, with real daemons taught over
``flexstate replay --feedback``: a refit fitted on swapped labels is refused by the gate
(logged with both estimates, counted, kept aside, never served); honest outcomes from another
setup pass it; a typo and a replayed duplicate are not learnt; a flood of outcomes for
unknown episodes during a refit stays bounded; a SIGTERM with a refit due leaves it pending
in the file and the next start refits; the versions kept beside the learnt file are the way
back."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import zenoh
from daemon_helpers import (
    Collector,
    another_setup,
    ellipse_sequence,
    replay_feedback,
    send_sequence,
)

from flexstate.io.persist import load_model
from flexstate_clients import wire
from synth import write_video

N_FRAMES = 40
BLOCK = dict(congestion_control=zenoh.CongestionControl.BLOCK)
OTHER = {"widen": "heighten", "heighten": "widen"}


def _flex_model(folder: Path) -> Path:
    from synthetic import train_tiny_flex_model

    path = folder / "tiny-flex.flexmodel"
    if not path.exists():
        train_tiny_flex_model(path)
    return path


def _dataset(root: Path, n: int, seed: int, *, swapped: bool = False, setup: bool = False) -> Path:
    """``n`` sequences in DATA/<label>/ (the label replay tells as the outcome): swapped puts
    each in the other action's folder; ``setup`` films them in another setup (a grey
    background, less contrast)."""
    for i in range(n):
        action = ("widen", "heighten")[i % 2]
        frames = ellipse_sequence(action, N_FRAMES, seed=seed + i)
        if setup:
            frames = another_setup(frames)
        folder = root / (OTHER[action] if swapped else action)
        folder.mkdir(parents=True, exist_ok=True)
        write_video(folder / f"s{seed}-{i}.avi", frames)
    return root


def _conf(tmp: Path, text: str) -> tuple[str, str]:
    path = tmp / f"serve-{time.monotonic_ns()}.toml"
    path.write_text(text)
    return "--config", str(path)


def _info(path: Path) -> tuple[dict, str]:
    run = [sys.executable, "-m", "flexstate_service.cli", "info", str(path)]
    doc = json.loads(subprocess.run([*run, "--json"], capture_output=True, text=True, check=True).stdout)
    return doc, subprocess.run(run, capture_output=True, text=True, check=True).stdout


def learning(st: dict) -> dict:
    return st["learning"]


def test_swapped_labels_are_refused_honest_ones_from_another_setup_pass_typos_and_duplicates_are_not_learnt(
        daemon_factory, tmp_path) -> None:
    model_path = _flex_model(tmp_path)
    start_id = load_model(model_path).model_id
    out = tmp_path / "learnt.flexmodel"
    d = daemon_factory("--learn-to", str(out), "--refit-every", "6", model_path=model_path)
    # 1. Six outcomes with swapped labels: the refit they bring is refused, never served.
    report = replay_feedback(d, _dataset(tmp_path / "swapped", 6, 4000, swapped=True), tmp_path)
    assert report["learning"]["learnt"] == 6, report["learning"]
    with d.session() as s:
        st = d.wait_status(s, lambda st: learning(st)["refits_refused"] + learning(st)["refits"] >= 1
                           and learning(st)["unwritten"] == 0, timeout=60)
        lr = learning(st)
        assert lr["refits_refused"] == 1 and lr["refits"] == 0, (lr, d.log()[-3000:])
        assert st["model_id"] == start_id and lr["learnt_model_id"] == start_id
        gate = lr["last_gate"]
        assert not gate["passed"] and gate["candidate"] < gate["current"] - 0.05, gate
        # The model contradicted them with confidence: suspect, listed, never evidence.
        assert lr["suspect"] == 6 and len(lr["suspect_outcomes"]) == 6 and gate["n_suspect"] == 6
        assert {x["answer"] for x in lr["suspect_outcomes"]} <= {"widen", "heighten"}
        assert gate["n_trusted"] == 16 and gate["n_told"] == 0
    line = next(x for x in d.log().splitlines() if "refit_refused" in x)
    assert "current=1.0" in line and f"candidate={gate['candidate']}" in line, line
    # The file says it and keeps the old read-out; the refused refit is kept aside, and its
    # suspect outcomes left the kept set with it.
    info, text = _info(out)
    assert info["model_id"] == start_id and info["refits_refused"] == 1 and "refits refused: 1" in text
    assert info["kept_episodes"] == 16 and info["fitted_on"] == 16
    aside = Path(info["last_refused"]["kept_aside"])
    refused = load_model(aside)
    assert refused.model_id == info["last_refused"]["model_id"] != start_id and len(refused.training) == 22

    # 2. Six honest outcomes filmed in another setup: the refit passes and is served.
    data = _dataset(tmp_path / "setup", 6, 5000, setup=True)
    report = replay_feedback(d, data, tmp_path)
    assert report["learning"]["learnt"] == 6 and report["learning"]["rejected"] == 0, report["learning"]
    with d.session() as s:
        st = d.wait_status(s, lambda st: learning(st)["refits"] == 1 and learning(st)["unwritten"] == 0, timeout=60)
        lr = learning(st)
        assert lr["refits"] == 1 and lr["refits_refused"] == 1, (lr, d.log()[-3000:])
        assert lr["last_gate"]["passed"] and lr["last_gate"]["n_told"] + lr["last_gate"]["n_suspect"] == 6
        refitted = lr["learnt_model_id"]
        assert refitted != start_id
        # 3. The same videos again: the same numbers, not learnt twice; the swapped ones too.
        again = replay_feedback(d, data, tmp_path)["learning"]
        assert again["learnt"] == 0 and again["rejected_reasons"] == {"duplicate_content": 6}, again
        # 4. A typo: refused by reason, the actions unchanged.
        col = Collector()
        col.subscribe(s, d.keys)
        send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=5100), "typo", label="widen")
        assert col.wait_final("typo") is not None
        s.put(d.keys.outcome, wire.pack({"v": 1, "episode": "typo", "label": "widne"}), **BLOCK)
        st = d.wait_status(s, lambda st: learning(st)["rejected_reasons"].get("label_not_allowed") == 1)
    lr = learning(st)
    assert lr["rejected_reasons"].get("label_not_allowed") == 1 and lr["learn_actions"] == ["heighten", "widen"]
    assert st["model_id"] == refitted and st["actions"] == ["heighten", "widen"] and lr["learnt"] == 12
    assert "label=widne" in d.log()
    assert d.stop() == 0
    info, text = _info(out)
    assert info["model_id"] == refitted and info["fitted_on"] == info["kept_episodes"] == 22
    assert info["training_episodes"] == {"heighten": 11, "widen": 11}
    assert "read-out fitted on 22 of 22 kept episodes" in text
    versions = [v for v in info["versions"] if not v["refused"]]
    assert [v["model_id"] for v in versions] == [refitted] and versions[0]["gate"]["passed"]


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_a_flood_during_a_refit_is_bounded_a_sigterm_leaves_the_refit_pending_and_versions_go_back(
        daemon_factory, tmp_path, monkeypatch) -> None:
    model_path = _flex_model(tmp_path)
    start_id = load_model(model_path).model_id
    out = tmp_path / "learnt.flexmodel"
    hold = tmp_path / "hold-refit"
    hold.touch()
    monkeypatch.setenv("FLEXSTATE_TEST_HOLD_REFIT", str(hold))      # the refit's child waits for it
    d = daemon_factory("--learn-to", str(out), "--refit-every", "2", *_conf(tmp_path, "learn_waiting = 1000\n"),
                       model_path=model_path)
    col = Collector()
    n_flood = 20_000
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        for k, action in enumerate(("widen", "heighten")):
            send_sequence(s, d.keys, ellipse_sequence(action, N_FRAMES, seed=6000 + k), f"f-{k}", label=action,
                          seq0=100 * k)
            assert col.wait_final(f"f-{k}") is not None
            s.put(d.keys.outcome, wire.pack({"v": 1, "episode": f"f-{k}", "label": action}), **BLOCK)
        st = d.wait_status(s, lambda st: learning(st)["refit_running"], timeout=30)
        assert learning(st)["refit_running"] and not out.exists(), learning(st)   # 2 outcomes: not a batch yet
        rss0 = _rss_kb(d.proc.pid)
        pub = s.declare_publisher(d.keys.outcome, **BLOCK)
        for i in range(n_flood):
            pub.put(wire.pack({"v": 1, "episode": f"nobody-{i}", "label": "widen"}))
        # Frames still flow and are scored while the refit is held and the flood expires.
        send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=6100), "during", label="widen", seq0=500)
        assert col.wait_final("during", timeout=20) is not None
        st = d.wait_status(s, lambda st: sum(learning(st)["rejected_reasons"].values()) >= n_flood, timeout=30)
        lr = learning(st)
        assert lr["refit_running"], "the refit is still held: the flood expired without it"
        reasons = lr["rejected_reasons"]
        # Nothing lost: every outcome counted, as expired waiting for its start, or refused
        # because 1000 already waited (the cap bit).
        assert reasons.get("unknown_episode", 0) + reasons.get("waiting_full", 0) == n_flood, reasons
        assert reasons.get("waiting_full", 0) > 0 and lr["waiting_outcomes"] <= 1000, lr
        grew_mb = (_rss_kb(d.proc.pid) - rss0) / 1024
        assert grew_mb < 30, grew_mb
        assert st["counters"]["dropped"] == 0
    # SIGTERM with the refit still running: the stop does not wait for it, the file says it.
    t0 = time.monotonic()
    assert d.stop() == 0
    assert time.monotonic() - t0 < 8.0
    left = load_model(out)
    assert left.model_id == start_id and left.meta["refit_pending"] is True
    assert left.training.counts(online_only=True) == {"heighten": 1, "widen": 1}
    info, text = _info(out)
    assert info["refit_pending"] and "refit pending" in text
    assert "read-out fitted on 16 of 18 kept episodes" in text
    # The next start refits first, with no new outcome; the pending mark goes.
    hold.unlink()
    d2 = daemon_factory("--learn-to", str(out), "--refit-every", "2", model_path=out)
    with d2.session() as s:
        st = d2.wait_status(s, lambda st: learning(st)["refits"] + learning(st)["refits_refused"] == 1
                            and learning(st)["unwritten"] == 0, timeout=60)
        assert learning(st)["refits"] == 1, (learning(st), d2.log()[-3000:])
        refitted = learning(st)["learnt_model_id"]
        assert st["model_id"] in (start_id, refitted)
    again = load_model(out)
    assert again.model_id == refitted != start_id and "refit_pending" not in again.meta
    assert again.training.n_fitted() == 18
    # Versions: the file the second daemon started from (its --learn-to) was kept before it
    # was replaced, and the served refit is a numbered version; either can be served again.
    info, text = _info(out)
    versions = {v["version"]: v for v in info["versions"] if not v["refused"]}
    assert sorted(versions) == [1, 2], info["versions"]
    assert load_model(versions[1]["path"]).model_id == start_id          # serve --model <it>: the way back
    assert versions[2]["model_id"] == refitted and versions[2]["gate"]["passed"]
    assert load_model(versions[2]["path"]).model_id == refitted and info["version"] == 2
    assert "version 1" in text and "version 2" in text
