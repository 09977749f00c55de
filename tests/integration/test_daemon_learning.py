"""On-line learning with the real daemon: outcomes told on ``<prefix>/<cam>/outcome``
are learnt and counted, every version is written atomically to ``--learn-to`` and a restarted
daemon goes on from it, every bad outcome is rejected by reason and changes nothing, a new
label starts a new action, and a refit is swapped in between episodes while frames flow."""

from __future__ import annotations

import signal
import time

import numpy as np
import zenoh
from daemon_helpers import Collector, ellipse_sequence, send_sequence

from flexstate.io.persist import load_model
from flexstate.methods.paper.classify import hard_states
from flexstate.methods.paper.features import frame_features
from flexstate.methods.paper.hmm import transition_counts
from flexstate.methods.paper.shapemes import shapeme_histograms
from flexstate_clients import wire

N_FRAMES = 40
BLOCK = dict(congestion_control=zenoh.CongestionControl.BLOCK)


def tell(session, keys, episode: str, label, **extra) -> None:
    msg = {"v": 1, "episode": episode, "label": label, **extra}
    session.put(keys.outcome, wire.pack(msg), **BLOCK)


def offline_counts(model, episodes) -> np.ndarray:
    """The transition counts offline training on ``episodes`` adds to ``model``'s, computed
    without the daemon: each episode's strided frames, key points drawn from a generator
    seeded by the model's seed (as the daemon seeds each episode), SH, hard states, counts."""
    counts = model.counts.copy()
    for frames, label in episodes:
        strided = frames[:: model.stride]
        desc, missing = frame_features(strided, model.config.features, np.random.default_rng(model.seed))
        states = hard_states(model.state_space, shapeme_histograms(desc, model.shapemes), missing)
        counts[list(model.actions).index(label)] += transition_counts([states], model.n_states)
    return counts


def learning(st: dict) -> dict:
    return st["learning"]


def every_write(tmp_path) -> tuple[str, str]:
    """Flags for a daemon that writes --learn-to after every learnt outcome (batches of 1)."""
    conf = tmp_path / "write-every.toml"
    conf.write_text("learn_write_every = 1\n")
    return "--config", str(conf)


def test_told_outcomes_are_learnt_counted_written_and_equal_offline_counts(daemon_factory, tmp_path,
                                                                            tiny_model_path) -> None:
    out = tmp_path / "learnt.flexmodel"
    d = daemon_factory("--learn-to", str(out), "--refit-every", "0", *every_write(tmp_path))
    model = load_model(tiny_model_path)
    plan = [("ep-0", "widen", 601), ("ep-1", "heighten", 602), ("ep-2", "widen", 603), ("ep-3", "heighten", 604)]
    col = Collector()
    ids = []
    with d.session() as s:
        subs = col.subscribe(s, d.keys)
        st0 = d.status(s)
        assert learning(st0)["enabled"] and learning(st0)["learnt"] == 0
        assert learning(st0)["training_episodes"] == {"heighten": 4, "widen": 4}
        for k, (ep, action, seed) in enumerate(plan):
            send_sequence(s, d.keys, ellipse_sequence(action, N_FRAMES, seed=seed), ep, label=action, seq0=1000 * k)
            assert col.wait_final(ep) is not None, d.log()[-2000:]
            tell(s, d.keys, ep, action, t_ns=time.time_ns())
            st = d.wait_status(s, lambda st, k=k: learning(st)["learnt"] == k + 1 and learning(st)["written"] == k + 1)
            assert learning(st)["learnt"] == k + 1, learning(st)
            ids.append(learning(st)["learnt_model_id"])
        send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=605), "ep-4", label="widen", seq0=5000)
        assert col.wait_final("ep-4") is not None
        st = d.wait_status(s, lambda st: st["counters"]["pending"] == 0)
        for sub in subs:
            sub.undeclare()

    # Every belief and decision of an episode carries the model that scored it: episode k was
    # scored by the model that had learnt the k episodes before it.
    served = [model.model_id, *ids]
    assert len(set(served)) == 5
    for k, ep in enumerate(["ep-0", "ep-1", "ep-2", "ep-3", "ep-4"]):
        assert {b["model_id"] for b in col.beliefs_of(ep)} == {served[k]}, ep
        assert {x["model_id"] for x in col.decisions if x["episode"] == ep} == {served[k]}
    assert st["model_id"] == served[4]
    lr = learning(st)
    assert lr["outcomes"] == 4 and lr["rejected"] == 0 and lr["rejected_reasons"] == {}
    assert lr["training_episodes"] == {"heighten": 6, "widen": 6}
    assert lr["online_episodes"] == {"heighten": 2, "widen": 2}
    assert lr["learnt_from"] == served[3] and lr["lineage_length"] == 4
    # The written model is the last version, with exactly offline training's counts.
    learnt = load_model(out)
    assert learnt.model_id == served[4]
    want = offline_counts(model, [(ellipse_sequence(a, N_FRAMES, seed=sd), a) for _, a, sd in plan])
    assert not np.array_equal(want, model.counts)
    np.testing.assert_array_equal(learnt.counts, want)
    assert learnt.training.counts(online_only=True) == {"heighten": 2, "widen": 2}
    c = st["counters"]
    assert c["received"] == c["processed"] + c["decimated"] + c["dropped"] + c["bad"] + c["outside_episode"] + c["pending"]


def test_a_restarted_daemon_goes_on_from_the_learnt_file(daemon_factory, tmp_path) -> None:
    out = tmp_path / "learnt.flexmodel"
    d = daemon_factory("--learn-to", str(out), "--refit-every", "0", *every_write(tmp_path))
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=700), "a-0", label="widen")
        assert col.wait_final("a-0") is not None
        tell(s, d.keys, "a-0", "widen")
        st = d.wait_status(s, lambda st: learning(st)["written"] == 1)
        first_id = learning(st)["learnt_model_id"]
    assert d.stop() == 0
    d2 = daemon_factory("--learn-to", str(out), "--refit-every", "0", *every_write(tmp_path), model_path=out)
    col2 = Collector()
    with d2.session() as s:
        col2.subscribe(s, d2.keys)
        st = d2.status(s)
        assert st["model_id"] == first_id
        assert learning(st)["online_episodes"] == {"widen": 1}
        assert learning(st)["training_episodes"] == {"heighten": 4, "widen": 5}
        send_sequence(s, d2.keys, ellipse_sequence("heighten", N_FRAMES, seed=701), "b-0", label="heighten")
        assert col2.wait_final("b-0") is not None
        assert col2.final("b-0")["model_id"] == first_id
        tell(s, d2.keys, "b-0", "heighten")
        st = d2.wait_status(s, lambda st: learning(st)["written"] == 1)
    assert learning(st)["online_episodes"] == {"heighten": 1, "widen": 1}
    again = load_model(out)
    assert again.meta["lineage"][-1] == first_id
    assert again.training.counts() == {"heighten": 5, "widen": 5}
    # `flexstate info --json` says the same of the file.
    import json
    import subprocess
    import sys

    info = json.loads(subprocess.run([sys.executable, "-m", "flexstate_service.cli", "info", str(out), "--json"],
                                     capture_output=True, text=True, check=True).stdout)
    assert info["actions"] == ["heighten", "widen"] and info["model_id"] == again.model_id
    assert info["training_episodes"] == {"heighten": 5, "widen": 5}
    assert info["online_episodes"] == {"heighten": 1, "widen": 1}
    assert info["learnt_from"] == first_id and info["lineage"][-1] == first_id and len(info["lineage"]) == 2


def test_every_bad_outcome_is_rejected_by_reason_and_changes_nothing(daemon_factory, tmp_path) -> None:
    out = tmp_path / "learnt.flexmodel"
    conf = tmp_path / "serve.toml"
    conf.write_text("outcome_wait_s = 1.0\n")
    d = daemon_factory("--learn-to", str(out), "--refit-every", "0", "--learn-actions", "widen,heighten",
                       "--learn-hold", "1", "--config", str(conf))
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        st0 = d.status(s)
        for k, ep in enumerate(["old", "kept"]):
            send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=800 + k), ep, label="widen",
                          seq0=100 * k)
            assert col.wait_final(ep) is not None
        # Still open: its end never comes.
        send_sequence(s, d.keys, ellipse_sequence("widen", 10, seed=810), "open", label="widen", end=False,
                      seq0=300)
        d.wait_status(s, lambda st: (st["episode"] or {}).get("id") == "open")
        tell(s, d.keys, "never-seen", "widen")                 # unknown_episode (after its grace)
        tell(s, d.keys, "old", "widen")                        # no_longer_held (--learn-hold 1)
        tell(s, d.keys, "kept", "")                            # wire: empty label
        tell(s, d.keys, "kept", "w" * 257)                     # wire: over-long label
        tell(s, d.keys, "kept", 5)                             # wire: not a string
        s.put(d.keys.outcome, b"\xc1garbage", **BLOCK)         # wire: undecodable
        tell(s, d.keys, "kept", "fold")                        # label_not_allowed
        tell(s, d.keys, "open", "widen")                       # not_ended, after outcome_wait_s
        tell(s, d.keys, "open", "widen")                       # duplicate (told once)
        st = d.wait_status(s, lambda st: learning(st)["rejected"] >= 9, timeout=15)
    lr = learning(st)
    assert lr["rejected_reasons"] == {"unknown_episode": 1, "no_longer_held": 1, "wire": 4,
                                      "label_not_allowed": 1, "not_ended": 1, "duplicate": 1}, lr
    assert lr["outcomes"] == 9 and lr["learnt"] == 0 and lr["written"] == 0
    assert st["model_id"] == st0["model_id"] and lr["learnt_model_id"] == st0["model_id"]
    assert lr["training_episodes"] == learning(st0)["training_episodes"] and lr["online_episodes"] == {}
    assert lr["expired"] == 1 and lr["held_episodes"] == 1
    assert not out.exists()
    assert "outcome_rejected" in d.log()
    # The episode still held is learnt when told right: the rejections changed nothing.
    with d.session() as s:
        tell(s, d.keys, "kept", "widen")
        st = d.wait_status(s, lambda st: learning(st)["learnt"] == 1)
    assert learning(st)["learnt"] == 1 and learning(st)["online_episodes"] == {"widen": 1}


def test_a_new_label_starts_a_new_action(daemon_factory) -> None:
    d = daemon_factory("--learn", "--refit-every", "0", "--learn-actions", "heighten,widen,stretch")
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=900), "n-0", label="widen")
        assert col.wait_final("n-0") is not None
        tell(s, d.keys, "n-0", "stretch")
        d.wait_status(s, lambda st: learning(st)["learnt"] == 1)
        send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=901), "n-1", seq0=100)
        assert col.wait_final("n-1") is not None
        st = d.status(s)
    assert col.beliefs_of("n-0")[0]["actions"] == ["heighten", "widen"]
    b = col.beliefs_of("n-1")
    assert b[0]["actions"] == ["heighten", "widen", "stretch"] and len(b[0]["posterior"]) == 3
    assert set(col.final("n-1")["posterior"]) == {"heighten", "widen", "stretch"}
    assert st["actions"] == ["heighten", "widen", "stretch"]
    assert learning(st)["training_episodes"] == {"heighten": 4, "stretch": 1, "widen": 4}


def test_the_written_file_is_always_whole_and_a_sigkill_leaves_a_loadable_version(daemon_factory, tmp_path) -> None:
    """A reader polling the file while versions are written never sees a partial file; the
    daemon killed with SIGKILL while it writes leaves a version that loads (the previous or
    the new one). The kill lands at a random point of a run of writes: it tests the rename,
    not one chosen byte."""
    out = tmp_path / "learnt.flexmodel"
    d = daemon_factory("--learn-to", str(out), "--refit-every", "0", *every_write(tmp_path))
    col = Collector()
    reads, ids = 0, set()
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        for k in range(6):
            action = ("widen", "heighten")[k % 2]
            send_sequence(s, d.keys, ellipse_sequence(action, 20, seed=950 + k), f"w-{k}", label=action,
                          seq0=100 * k)
            assert col.wait_final(f"w-{k}") is not None
            tell(s, d.keys, f"w-{k}", action)
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                if out.exists():
                    ids.add(load_model(out).model_id)      # raises on a partial file
                    reads += 1
        d.wait_status(s, lambda st: learning(st)["written"] == 6)
        # Many quick versions (outcomes for 6 more episodes), then SIGKILL while they are written.
        for k in range(6, 12):
            send_sequence(s, d.keys, ellipse_sequence("widen", 20, seed=950 + k), f"w-{k}", label="widen",
                          seq0=100 * k)
        assert col.wait_final("w-11") is not None
        for k in range(6, 12):
            tell(s, d.keys, f"w-{k}", "widen")
        time.sleep(0.01)
    d.stop(signal.SIGKILL)
    assert reads > 0 and len(ids) >= 2
    last = load_model(out)                      # whole: some version, never half of one
    assert 6 <= sum(last.training.counts(online_only=True).values()) <= 12


def _flex_model(folder):
    # beside the service tests (daemon_helpers puts that folder on the path)
    from synthetic import train_tiny_flex_model

    path = folder / "tiny-flex.flexmodel"
    train_tiny_flex_model(path)
    return path


def test_a_refit_is_swapped_in_between_episodes_while_frames_flow(daemon_factory, tmp_path) -> None:
    """flexstate's method learns by refitting: with --refit-every 2 the refits run in the
    background while the next episodes stream; each episode is scored by one model from its
    first frame to its last, the model changes only between episodes, and every frame sent
    is accounted for once (one belief per processed frame, none twice)."""
    model_path = _flex_model(tmp_path)
    d = daemon_factory("--learn", "--refit-every", "2", model_path=model_path)
    col = Collector()
    episodes: list[str] = []
    after_refit = 0
    with d.session() as s:
        col.subscribe(s, d.keys)
        st = d.status(s)
        first_id = st["model_id"]
        pub = s.declare_publisher(d.keys.frames, **BLOCK)
        t_end = time.monotonic() + 120      # a refit here: a spawned process at nice 19, 5-15 s
        for k in range(2000):
            if time.monotonic() > t_end:
                break
            action = ("widen", "heighten")[k % 2]
            ep = f"r-{k}"
            # The start first, frames once it is applied: on a loaded machine a start can reach
            # the daemon after the 50 ms its first frames wait for it (they are then counted
            # outside_episode, a limit of its own, README); this test is about the swaps.
            s.put(d.keys.episode, wire.episode_msg("start", ep, time.time_ns(), action), **BLOCK)
            d.wait_status(s, lambda st, ep=ep: (st["episode"] or {}).get("id") == ep)
            send_sequence(s, d.keys, ellipse_sequence(action, N_FRAMES, seed=1000 + k), ep, label=action,
                          seq0=100 * k, publisher=pub, period_s=0.002, start=False)
            episodes.append(ep)
            tell(s, d.keys, ep, action)
            if learning(d.status(s))["refits"] >= 1:
                after_refit += 1
                if after_refit >= 3:
                    break
            time.sleep(0.1)
        for ep in episodes:
            assert col.wait_final(ep) is not None, ep
        # Outcomes told while a refit runs wait for it, then are learnt.
        st = d.wait_status(s, lambda st: st["counters"]["pending"] == 0
                           and learning(st)["learnt"] == len(episodes), timeout=60)
    lr = learning(st)
    assert lr["refits"] >= 1 and lr["refit_failures"] == 0, (lr, d.log()[-3000:])
    assert lr["learnt"] == len(episodes) and lr["rejected"] == 0
    served = []
    for ep in episodes:
        beliefs = col.beliefs_of(ep)
        ids = {b["model_id"] for b in beliefs}
        assert len(ids) == 1, (ep, ids)                        # one model per episode
        assert col.final(ep)["model_id"] in ids
        # Every processed frame of the episode scored once (its final decision counts them;
        # beliefs travel with congestion control DROP, so the test checks those it got).
        k = episodes.index(ep)
        frames = [b["frame"] for b in beliefs]
        assert col.final(ep)["n_processed"] == N_FRAMES // 2, col.final(ep)
        assert len(frames) == len(set(frames)) and set(frames) <= set(range(100 * k, 100 * k + N_FRAMES, 2)), (
            ep, frames)
        served.append(ids.pop())
    assert served[0] == first_id and served[-1] != first_id
    changes = [i for i in range(1, len(served)) if served[i] != served[i - 1]]
    assert changes, served
    c = st["counters"]
    assert c["received"] == len(episodes) * N_FRAMES
    assert c["processed"] == c["published"] == len(episodes) * N_FRAMES // 2
    assert sum(len(col.beliefs_of(ep)) for ep in episodes) >= 0.95 * c["processed"]
    assert c["dropped"] == c["bad"] == c["outside_episode"] == c["pending"] == 0
    assert st["model_id"] == lr["learnt_model_id"] or lr["refit_running"]


def test_flex_holds_a_new_action_until_its_second_episode(daemon_factory, tmp_path) -> None:
    model_path = _flex_model(tmp_path)
    d = daemon_factory("--learn", "--refit-every", "100", "--learn-actions", "heighten,widen,stretch",
                       model_path=model_path)
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        for k in range(2):
            ep = f"h-{k}"
            # A motion of its own (a tall ellipse going round): the gate lets a new action
            # in when it does not cost the trained ones their accuracy.
            send_sequence(s, d.keys, ellipse_sequence("heighten", N_FRAMES, seed=1100 + k)[::-1].copy(), ep,
                          seq0=100 * k)
            assert col.wait_final(ep) is not None
            tell(s, d.keys, ep, "stretch")
            st = d.wait_status(s, lambda st, k=k: learning(st)["learnt"] == k + 1)
            if k == 0:
                assert learning(st)["held_actions"] == {"stretch": 1}
                assert st["actions"] == ["heighten", "widen"] and learning(st)["refits"] == 0
        st = d.wait_status(s, lambda st: learning(st)["refits"] == 1, timeout=60)
        assert learning(st)["refits"] == 1, (learning(st), d.log()[-3000:])
        send_sequence(s, d.keys, ellipse_sequence("widen", N_FRAMES, seed=1102), "h-2", seq0=300)
        assert col.wait_final("h-2") is not None
        st = d.status(s)
    assert st["actions"] == ["heighten", "widen", "stretch"] and learning(st)["held_actions"] == {}
    assert col.beliefs_of("h-2")[0]["actions"] == ["heighten", "widen", "stretch"]


def test_replay_feedback_teaches_the_daemon_every_sequence(daemon_factory, tmp_path) -> None:
    import json
    import subprocess
    import sys

    from synth import write_video

    root = tmp_path / "data"
    plan = [("heighten", 1201), ("widen", 1202), ("heighten", 1203), ("widen", 1204)]
    for i, (action, seed) in enumerate(plan):
        (root / action).mkdir(parents=True, exist_ok=True)
        write_video(root / action / f"seq{i}.avi", ellipse_sequence(action, N_FRAMES, seed=seed))
    out = tmp_path / "learnt.flexmodel"
    d = daemon_factory("--learn-to", str(out), "--refit-every", "0", *every_write(tmp_path))
    report_path = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "replay", str(root), "-e", d.endpoint,
                           "--prefix", d.prefix, "--cam", d.cam, "--feedback", "--report", str(report_path),
                           "--check", "--connect-timeout", "20", "--settle", "10"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr + d.log()[-3000:]
    report = json.loads(report_path.read_text())
    assert report["outcomes_sent"] == 4
    lr = report["learning"]
    assert lr["enabled"] and lr["learnt"] == 4 and lr["rejected"] == 0, lr
    assert lr["online_episodes"] == {"heighten": 2, "widen": 2}
    assert "outcomes sent 4: learnt 4" in proc.stdout
    assert load_model(out).training.counts(online_only=True) == {"heighten": 2, "widen": 2}


def test_learning_at_another_stride_than_the_model_is_refused_before_serving(tiny_model_path, tmp_path) -> None:
    import subprocess
    import sys

    for extra in (["--learn", "--stride", "1"], ["--learn-to", str(tmp_path / "no" / "such" / "m.flexmodel")]):
        proc = subprocess.run([sys.executable, "-m", "flexstate_service.serve", "--model", str(tiny_model_path),
                               "--listen", "tcp/127.0.0.1:0", *extra], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and ("--stride 1" in lines[0] or "does not exist" in lines[0]), lines
