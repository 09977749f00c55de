"""``flexstate replay``: frames over Zenoh at a paced rate, episodes, and an honest report.
Against the real daemon (tiny model, stride 2); what the replay put on the wire is seen by a
subscriber of the test's own (``SenderTap``), what the daemon made of it by its counters and
its published decisions."""

from __future__ import annotations

import json
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import zenoh
from daemon_helpers import (
    Collector,
    DaemonProc,
    SenderTap,
    free_endpoint,
    peer_config,
    start_daemon,
)

from flexstate.errors import FlexstateError
from flexstate.io.data import find_dataset, read_frames
from flexstate_clients.replay import Pacer, check_report, find_sequences, report_table
from flexstate_service.cli import main
from synth import ELLIPSE_ACTIONS as ACTIONS
from synth import ellipse_sequence, write_video

N_FRAMES = 30
SEEDS = {("heighten", 0): 301, ("heighten", 1): 302, ("widen", 0): 303, ("widen", 1): 304}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("replay") / "data"
    for (action, i), seed in SEEDS.items():
        write_video(root / action / f"seq{i:02d}.avi", ellipse_sequence(action, N_FRAMES, seed=seed))
    return root


def _replay(argv: list[str], capsys) -> tuple[int, str, str]:
    rc = main(["replay", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


class _Watch:
    """The test's own session beside the daemon: a tap on what the replay sends and a
    collector of what the daemon publishes. It listens on an endpoint of its own, which the
    replay is pointed at too (``targets``), so it sees the frames from the first one."""

    def __init__(self, daemon: DaemonProc) -> None:
        self.daemon = daemon
        self.endpoint = free_endpoint()
        self.session = zenoh.open(peer_config(listen=self.endpoint, connect=daemon.endpoint))
        self.tap = SenderTap(self.session, daemon.keys)
        self.col = Collector()
        self.subs = self.col.subscribe(self.session, daemon.keys)
        daemon.status(self.session)    # the daemon's queryable reached through this link

    def targets(self) -> list[str]:
        return ["-e", self.daemon.endpoint, "-e", self.endpoint, "--prefix", self.daemon.prefix,
                "--cam", self.daemon.cam]

    def close(self) -> None:
        self.tap.close()
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def replay_daemon(tmp_path_factory, tiny_model_path: Path):
    """One daemon for this module's runs (a start costs seconds): every run has episodes of
    its own, and the tests compare the daemon's counters over their run."""
    d = start_daemon(tmp_path_factory.mktemp("replay-daemon"), tiny_model_path)
    yield d
    d.stop()


@pytest.fixture
def watch(replay_daemon: DaemonProc):
    w = _Watch(replay_daemon)
    yield w
    w.close()


def test_replay_sends_every_frame_in_episodes_and_accounts_for_it(dataset: Path, tmp_path: Path, watch,
                                                                 capsys) -> None:
    # One more sequence the daemon must reject frame by frame: the wrong frame size.
    data = tmp_path / "data"
    for ref in find_dataset(dataset).sequences:
        (data / ref.action).mkdir(parents=True, exist_ok=True)
        (data / ref.action / ref.path.name).write_bytes(ref.path.read_bytes())
    small = write_video(data / "widen" / "small.avi", np.full((7, 48, 48), 90, np.uint8))
    report_file = tmp_path / "report.json"
    before = watch.daemon.status(watch.session)["counters"]
    rc, out, err = _replay([str(data), *watch.targets(), "--report", str(report_file), "--json"], capsys)
    assert rc == 0, err
    report = json.loads(out)
    assert json.loads(report_file.read_text()) == report
    refs = find_dataset(data).sequences
    videos = [read_frames(r.path) for r in refs]
    total = sum(len(v) for v in videos)
    frames = watch.tap.wait_frames(total)
    after = watch.daemon.status(watch.session)["counters"]
    # The daemon's counters over this run.
    counters = {k: after[k] - before[k] for k in after if isinstance(after[k], int)}
    counters["bad_reasons"] = {k: v - before["bad_reasons"].get(k, 0) for k, v in after["bad_reasons"].items()
                               if v - before["bad_reasons"].get(k, 0)}

    assert report["sent"] == total == counters["received"] == len(frames)
    # Every frame is accounted for, by the daemon's own counters.
    assert report["processed"] == counters["processed"] > 0
    assert report["decimated"] == counters["decimated"] > 0
    assert report["rejected"] == counters["bad"] + counters["outside_episode"] == len(small_frames := read_frames(small))
    assert counters["bad_reasons"] == {"size": len(small_frames)}
    assert report["dropped"] == 0 and report["accounted"] is True
    assert report["sent"] == (report["processed"] + report["decimated"] + report["dropped"]
                              + report["rejected"])
    assert report["beliefs_received"] == counters["processed"] == len(watch.col.beliefs)
    # The sequence the daemon scored nothing of is the one --check names.
    assert check_report(report) == ["no final decision for widen/small"]

    # One episode per sequence, start before end, the label from the folder.
    control = list(watch.tap.control)
    episodes = [c["episode"] for c in control[::2]]
    assert len(set(episodes)) == len(refs)
    assert [(c["kind"], c["episode"], c.get("label")) for c in control] == [
        (k, ep, r.action) for ep, r in zip(episodes, refs, strict=True) for k in ("start", "end")]
    assert counters["outside_episode"] == 0
    # seq counts source frames over the whole run; the pixels are the video's, row-major.
    assert [f["seq"] for f in frames] == list(range(total))
    expected = [(zlib.crc32(f.tobytes()), list(f.shape)) for video in videos for f in video]
    assert [(f["crc"], f["shape"]) for f in frames] == expected
    assert all(f["dtype"] == "uint8" for f in frames)

    # Each sequence: the decision the daemon published, against its label.
    by_ep = {(d["episode"], d["kind"]): d for d in watch.col.decisions}
    scored = [(s, ref, ep) for s, ref, ep in zip(report["sequences"], refs, episodes, strict=True)
              if ref.path != small]
    assert len(scored) == len(SEEDS)
    for s, ref, ep in scored:
        early, final = by_ep[(ep, "early")], by_ep[(ep, "final")]
        assert (s["path"], s["label"], s["episode"], s["cam"]) == (str(ref.path), ref.action, ep, "cam0")
        assert (s["decision"], s["decision_kind"], s["decision_source_frame"]) == (
            early["action"], "early", early["frame"])
        assert s["decision_frame"] == early["frame"] - early["first_frame"]
        assert s["final_decision"] == final["action"] and s["final_frame"] == final["frame"] - final["first_frame"]
        assert s["beliefs"] == len(watch.col.beliefs_of(ep)) == len(range(0, N_FRAMES, 2))
        assert s["correct"] is (early["action"] == ref.action)
    right = sum(bool(s["correct"]) for s in report["sequences"])
    assert report["accuracy"] == right / len(refs)

    lat = report["latency_ms"]
    assert lat["n"] == report["beliefs_received"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert set(report["daemon_latency_ms"]) >= {"p50", "p99", "max"}
    assert report["rate"]["target_hz"] == 1000.0 and report["rate"]["achieved_hz"] > 0


def test_the_table_and_live_decisions(dataset: Path, tmp_path: Path, watch, capsys) -> None:
    rc, out, err = _replay([str(dataset), *watch.targets(), "--report", str(tmp_path / "r.json")], capsys)
    assert rc == 0
    assert f"frames sent        {4 * N_FRAMES}" in out and "accounted        yes" in out
    assert "latency capture->belief received" in out
    rows = [line for line in out.splitlines() if line.startswith(ACTIONS)]
    assert len(rows) == 4 and all(f" {N_FRAMES} " in r for r in rows)
    # Every decision the daemon published is shown live, once.
    kinds = [d["kind"] for d in watch.col.decisions]
    assert kinds.count("early") == 4 and kinds.count("final") == 4
    assert err.count("EARLY decision") == 4 and err.count("FINAL decision") == 4
    assert "more sequences" not in out
    # A long --loop run has thousands of sequences: the table shows the first ones only.
    short = report_table(json.loads((tmp_path / "r.json").read_text()), max_rows=3)
    assert len([line for line in short.splitlines() if line.startswith(ACTIONS)]) == 3
    assert "... and 1 more sequences" in short


def test_pacing_never_runs_ahead_of_the_rate(tmp_path: Path, watch, capsys) -> None:
    video = write_video(tmp_path / "one.avi", ellipse_sequence("widen", 60, seed=5))
    rc, out, _ = _replay([str(video), "--label", "widen", "--rate", "400", *watch.targets(), "--json"], capsys)
    assert rc == 0
    report = json.loads(out)
    stamps = [f["t_capture_ns"] for f in watch.tap.wait_frames(60)]
    assert report["sequences"][0]["label"] == "widen" and report["sent"] == 60
    # 60 frames at 400 Hz span at least 59 periods of 2.5 ms (the stamps the frames carry).
    assert (stamps[-1] - stamps[0]) / 1e6 >= 59 * 2.5 - 0.5
    assert report["rate"]["achieved_hz"] <= 400 * 1.01


def test_speed_and_loop(tmp_path: Path, watch, capsys) -> None:
    video = write_video(tmp_path / "one.avi", ellipse_sequence("widen", 10, seed=6))
    rc, out, _ = _replay([str(video), "--rate", "100", "--speed", "4", "--loop", "3", *watch.targets(),
                          "--json"], capsys)
    report = json.loads(out)
    seqs = [f["seq"] for f in watch.tap.wait_frames(30)]
    episodes = {c["episode"] for c in watch.tap.control}
    assert rc == 0 and report["sent"] == 30 and seqs == list(range(30))
    assert len(episodes) == 3 and len(report["sequences"]) == 3
    assert report["rate"]["target_hz"] == 400.0


def _lossy_link(prefix: str, *, fallback: bool) -> list[str]:
    """``--cfg`` for the replay's own session: Zenoh's access control drops every decision
    published to it and its recovery queries to the daemon's cache (a link that loses them),
    and with ``fallback=False`` also its queries to the decision queryable."""
    deny = [{"id": "live", "messages": ["put"], "flows": ["ingress"], "permission": "deny",
             "key_exprs": [f"{prefix}/cam0/decision"]},
            {"id": "recovery", "messages": ["query"], "flows": ["egress"], "permission": "deny",
             "key_exprs": [f"{prefix}/cam0/decision/@adv/**"]}]
    if not fallback:
        deny.append({"id": "fallback", "messages": ["query"], "flows": ["egress"], "permission": "deny",
                     "key_exprs": [f"{prefix}/cam0/decision"]})
    acl = {"enabled": True, "default_permission": "allow", "rules": deny,
           "subjects": [{"id": "loopback", "interfaces": ["lo"]}],
           "policies": [{"rules": [r["id"] for r in deny], "subjects": ["loopback"]}]}
    return ["--cfg", "access_control:" + json.dumps(acl)]


def test_lost_final_decisions_are_fetched_from_the_decision_queryable(dataset: Path, watch, capsys) -> None:
    rc, out, err = _replay([str(dataset), *watch.targets(), "--json", "--check", "--settle", "0.5",
                            "--quiet", *_lossy_link(watch.daemon.prefix, fallback=True)], capsys)
    assert rc == 0, err
    report = json.loads(out)
    finals = {d["episode"]: d["action"] for d in watch.col.decisions if d["kind"] == "final"}
    assert len(finals) == len(report["sequences"]) == 4
    assert {s["episode"]: s["final_decision"] for s in report["sequences"]} == finals
    assert report["decisions_received"] == 8   # each early and final once, no duplicates
    assert "no final decision" not in err
    # The same link without the queryable: nothing else brought them.
    rc, out, err = _replay([str(dataset / "widen" / "seq00.avi"), *watch.targets(), "--json", "--check",
                            "--settle", "0.5", "--quiet", *_lossy_link(watch.daemon.prefix, fallback=False)],
                           capsys)
    assert rc == 1 and "no final decision for" in err
    assert json.loads(out)["decisions_received"] == 0


def test_no_daemon_is_exit_3_not_a_hang(tmp_path: Path, capsys) -> None:
    video = write_video(tmp_path / "one.avi", np.full((5, 16, 16), 90, np.uint8), 30.0)
    t = time.monotonic()
    rc, _, err = _replay([str(video), "-e", free_endpoint(), "--connect-timeout", "0.5"], capsys)
    assert rc == 3 and "nobody subscribes to flexstate/cam0/frames" in err
    assert time.monotonic() - t < 10


@pytest.mark.parametrize("label", ["", "x" * 257])
def test_a_label_the_daemon_would_refuse_is_a_usage_error(tmp_path: Path, capsys, label: str) -> None:
    video = write_video(tmp_path / "one.avi", np.full((5, 16, 16), 90, np.uint8), 30.0)
    rc, _, err = _replay([str(video), "--label", label, "-e", free_endpoint()], capsys)
    assert rc == 2 and "--label" in err and "at most 256 characters" in err


def test_bad_data_paths_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(FlexstateError, match="no such file"):
        find_sequences(tmp_path / "missing")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(FlexstateError, match="not a video"):
        find_sequences(tmp_path / "notes.txt")
    with pytest.raises(FlexstateError):
        find_sequences(tmp_path)  # a folder of neither frames nor action folders


def test_check_names_what_is_missing() -> None:
    good = {"accounted": True, "beliefs_received": 5, "processed": 5,
            "sequences": [{"name": "a/s0", "final_decision": "a"}]}
    assert check_report(good) == []
    bad = {**good, "accounted": False, "beliefs_received": 4,
           "sequences": [{"name": "a/s0", "final_decision": None}]}
    problems = check_report(bad)
    assert len(problems) == 3 and "a/s0" in problems[2] and "4 beliefs" in problems[1]


@pytest.mark.parametrize("spin_ns", [0, 250_000])
def test_pacer_holds_the_schedule(spin_ns: int) -> None:
    pacer = Pacer(2000.0, spin_ns=spin_ns)
    pacer.start()
    t0 = pacer.t0
    stamps = [pacer.wait() for _ in range(200)]
    assert stamps[-1] - t0 >= 199 * 500_000   # frame i is never released before t0 + i/rate
    assert all(b >= a for a, b in zip(stamps, stamps[1:], strict=False))
    assert len(pacer.late_ns) == 200 and min(pacer.late_ns) >= 0


def test_latency_histogram_buckets_by_hand():
    from flexstate_clients.replay import latency_histogram

    h = latency_histogram([0.1, 0.5, 0.6, 1.0, 3.0, 999.0, 2000.0])
    # (.., 0.5] gets 0.1 and 0.5; (0.5, 1] gets 0.6 and 1.0; (2, 5] gets 3; (500, 1000] 999; > 1 s 2000
    assert h["counts"] == [2, 2, 0, 1, 0, 0, 0, 0, 0, 0, 1, 1]
    assert len(h["counts"]) == len(h["edges_ms"]) + 1
    assert sum(latency_histogram([])["counts"]) == 0


def test_frame_intervals_take_constant_memory_and_keep_their_percentiles() -> None:
    """A histogram, not a list (docs/performance.md, *Small costs behind choices in the
    code*): 200,000 intervals take the
    memory ten did (a list of them would be over 1.6 MB), and the percentiles stay within the
    1 % bins of the exact ones."""
    import tracemalloc

    from flexstate_clients.replay import IntervalHistogram, percentiles

    rng = np.random.default_rng(0)
    values = rng.lognormal(np.log(1e6), 0.3, size=200_000).astype(np.int64)   # ~1 ms apart
    hist = IntervalHistogram()
    for v in values[:10].tolist():
        hist.add(v)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for v in values[10:].tolist():
        hist.add(v)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 10_000                       # bytes, for 199,990 more intervals
    got, exact = hist.summary_ms(), percentiles((values / 1e6).tolist())
    assert got["n"] == exact["n"] == 200_000 and got["max"] == exact["max"]
    assert got["mean"] == pytest.approx(exact["mean"], rel=1e-6)
    for q in ("p50", "p99"):
        assert exact[q] <= got[q] * 1.0001 and got[q] <= exact[q] * 1.0101


def test_a_decision_brought_twice_is_kept_once_at_any_count() -> None:
    """Recovery and the queryable may bring a decision again; the check is a set lookup,
    not a scan of every decision so far (docs/performance.md, *Small costs behind choices in
    the code*)."""
    from types import SimpleNamespace

    from flexstate_clients import wire
    from flexstate_clients.replay import _Inbox

    inbox = _Inbox("replay-x")

    def sample(episode: str, kind: str):
        msg = {"v": 1, "cam": "c", "episode": episode, "kind": kind, "action": "a", "probability": 0.9,
               "posterior": {"a": 0.9}, "frame": 1, "n_processed": 1, "t_publish_ns": 1}
        data = wire.pack(msg)
        return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))

    for i in range(20_000):
        inbox.on_decision(sample(f"replay-x-{i}", "final"))
    for i in (0, 9_999, 19_999):
        inbox.on_decision(sample(f"replay-x-{i}", "final"))
    inbox.on_decision(sample("replay-x-0", "early"))
    assert len(inbox.decisions) == 20_001 and len(inbox.seen) == 20_001
    assert inbox.wait_decision("replay-x-19999", "final", 0.0, lambda: None)
    assert not inbox.wait_decision("replay-x-19999", "early", 0.0, lambda: None)


def test_a_flat_folder_of_videos_replays_with_its_label(tmp_path: Path, watch, capsys) -> None:
    # `replay DIR --label L` refused DIR/<video>.avi ("no action folders").
    flat = tmp_path / "flat"
    for i in range(2):
        write_video(flat / f"take{i}.avi", ellipse_sequence("widen", 6, seed=40 + i))
    (flat / "notes.txt").write_text("not a sequence: ignored")
    seqs = find_sequences(flat, "widen")
    assert [(Path(s.path).name, s.label, s.name) for s in seqs] == [("take0.avi", "widen", "take0"),
                                                                    ("take1.avi", "widen", "take1")]
    rc, out, err = _replay([str(flat), "--label", "widen", *watch.targets(), "--json", "--quiet",
                            "--rate", "0", "--check"], capsys)
    assert rc == 0, err
    starts = [m for m in watch.tap.control if m["kind"] == "start"]
    report = json.loads(out)
    assert report["sent"] == 12 and [s["label"] for s in report["sequences"]] == ["widen"] * 2
    # The start tells the sequence's own name (what `flexstate record` names the video by).
    assert [(m["label"], m["name"]) for m in starts] == [("widen", "take0"), ("widen", "take1")]


def test_a_dataset_with_an_image_beside_its_action_folders_is_a_dataset(tmp_path: Path) -> None:
    # The dev set has preview.png beside success/ and failure/: it was replayed as one frame.
    import cv2

    root = tmp_path / "data"
    for action in ("widen", "heighten"):
        write_video(root / action / "seq0.avi", ellipse_sequence(action, 6, seed=1))
    cv2.imwrite(str(root / "preview.png"), np.zeros((8, 8), np.uint8))
    seqs = find_sequences(root)
    assert sorted((s.label, s.name) for s in seqs) == [("heighten", "heighten/seq0"), ("widen", "widen/seq0")]
    frames = tmp_path / "frames"          # a frame folder is still one sequence
    frames.mkdir()
    for i in range(3):
        cv2.imwrite(str(frames / f"{i:03d}.png"), np.zeros((8, 8), np.uint8))
    assert [s.name for s in find_sequences(frames, "x")] == ["frames"]
