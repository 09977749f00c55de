"""The recorder's logic (``Recorder``) fed by hand: which frame lands in which video, and
what is refused. The whole command over real Zenoh is in tests/integration/test_record_e2e.py."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from flexstate.io.data import find_dataset, read_frames
from flexstate_clients import wire
from flexstate_clients.record import Recorder, read_recording

H, W = 24, 32
MS = 1_000_000  # ns


def frame(i: int, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


class Feed:
    """Drives a Recorder on a fake arrival clock (seconds) and a sender clock (ns)."""

    def __init__(self, root: Path, **kw) -> None:
        self.rec = Recorder(root, grace_s=0.5, **kw)
        self.now = 0.0

    def ep(self, kind: str, episode: str, t_ns: int | None, label: str | None = None) -> bool:
        msg = {"v": wire.VERSION, "kind": kind, "episode": episode}
        if t_ns is not None:
            msg["t_ns"] = t_ns
        if label is not None:
            msg["label"] = label
        return self.rec.on_episode(wire.pack(msg), self.now)

    def fr(self, seq: int, t_ns: int, pixels: np.ndarray | None = None) -> bool:
        px = frame(seq) if pixels is None else pixels
        return self.rec.on_frame(px.tobytes(), wire.frame_meta(seq, t_ns, *px.shape), self.now)

    def wait(self, s: float) -> list[dict]:
        self.now += s
        return self.rec.poll(self.now)


def test_frames_land_in_their_episode_by_capture_time_whatever_the_arrival_order(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    # Frames 0-4 are captured before the start (t=10 ms) and 5-14 inside; 15-19 after the end
    # (t=25 ms). The start arrives after frames 5-7, the end before frames 13-19: the
    # capture clock decides, not the arrival order.
    for seq in range(8):
        f.fr(seq, (5 + seq) * MS)
    assert f.ep("start", "ep-1", 10 * MS, label="fold")
    for seq in range(8, 13):
        f.fr(seq, (5 + seq) * MS)
    assert f.ep("end", "ep-1", 20 * MS)
    for seq in range(13, 20):
        f.fr(seq, (5 + seq) * MS)
    assert f.wait(0.4) == []               # the frames wait for late messages
    done = f.wait(0.2)                     # placed; frame 15 (t=20 ms) is after the end: done
    assert [d["path"] for d in done] == ["fold/ep-1.avi"]
    video = read_frames(tmp_path / "fold" / "ep-1.avi")
    assert np.array_equal(video, np.stack([frame(s) for s in range(5, 15)]))  # bit-identical
    entry = done[0]
    assert (entry["frames"], entry["first_seq"], entry["last_seq"], entry["seq_gaps"]) == (10, 5, 14, 0)
    assert entry["fps"] == pytest.approx(1000.0)   # 1 ms between captures
    c = f.rec.counters
    assert (c["received"], c["recorded"], c["outside_episode"], c["bad"]) == (20, 10, 10, 0)


def test_the_folder_is_a_dataset_with_the_labels_as_actions(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    t = 0
    for i, label in enumerate(["widen", "heighten", "widen", None]):
        t += 10 * MS
        f.ep("start", f"run {i}/x", t, label=label)   # ids with a space and a slash
        for k in range(40):                             # more than the rate probe
            t += 2 * MS
            f.fr(i * 100 + k, t)
        t += MS
        f.ep("end", f"run {i}/x", t)
    f.wait(2.0)
    rec = f.rec.close()
    assert rec == []
    ds = find_dataset(tmp_path)
    assert ds.actions == ("heighten", "unlabelled", "widen")
    names = sorted(s.path.name for s in ds.sequences)
    # Spaces and slashes become '_', and a hash of the id says the name was changed.
    assert [n[:8] for n in names] == ["run_0_x-", "run_1_x-", "run_2_x-", "run_3_x-"]
    assert len(set(n[8:] for n in names)) == 4
    manifest = read_recording(tmp_path)
    assert [s["label"] for s in manifest["sequences"]] == ["widen", "heighten", "widen", None]
    assert all(s["frames"] == 40 and s["fps"] == pytest.approx(500.0) for s in manifest["sequences"])
    assert manifest["runs"][-1]["counters"]["recorded"] == 160
    for s in manifest["sequences"]:
        first = s["first_seq"]
        got = read_frames(tmp_path / s["path"])
        assert np.array_equal(got, np.stack([frame(first + k) for k in range(40)]))


def test_holes_in_the_numbering_are_counted_and_a_seq_going_back_is_refused(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    f.ep("start", "e", 0, label="a")
    for seq, t in [(0, 1), (1, 2), (4, 3), (3, 4), (5, 5), (9, 6)]:
        f.fr(seq, t * MS)
    f.ep("end", "e", 10 * MS)
    done = f.wait(1.0) + f.wait(1.0)
    assert done[0]["frames"] == 5 and done[0]["seq_gaps"] == 2 + 0 + 3
    assert f.rec.counters["bad_reasons"] == {"seq": 1}
    assert [s for s in range(10) if any(np.array_equal(x, frame(s)) for x in
                                        read_frames(tmp_path / "a" / "e.avi"))] == [0, 1, 4, 5, 9]


def test_bad_frames_and_messages_are_counted_and_lose_nothing(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    assert not f.rec.on_episode(b"\xc1 not msgpack", 0.0)
    assert not f.ep("end", "nobody", 1 * MS)                       # end without a start
    assert f.ep("start", "e", 2 * MS, label="a")
    assert not f.rec.on_frame(b"\x00" * 10, wire.frame_meta(0, 3 * MS, H, W), 0.0)  # wrong size
    assert not f.rec.on_frame(frame(0).tobytes(), None, 0.0)       # no metadata
    assert f.fr(1, 3 * MS) and f.fr(2, 4 * MS, frame(2, (H + 1, W)))  # shape changes mid-episode
    assert f.fr(3, 5 * MS)
    f.ep("end", "e", 9 * MS)
    f.wait(1.0)
    f.wait(1.0)
    c = f.rec.counters
    assert c["control_rejected"] == 2 and c["bad"] == 3
    assert c["bad_reasons"] == {"meta": 2, "shape": 1}
    assert np.array_equal(read_frames(tmp_path / "a" / "e.avi"), np.stack([frame(1), frame(3)]))


def test_an_episode_open_at_the_stop_is_not_kept_unless_asked(tmp_path: Path) -> None:
    for keep in (False, True):
        root = tmp_path / str(keep)
        f = Feed(root, keep_incomplete=keep)
        f.ep("start", "cut", 0, label="a")
        for seq in range(50):
            f.fr(seq, (seq + 1) * MS)
        f.wait(0.1)
        f.rec.close()
        files = sorted(p.name for p in (root / "a").iterdir()) if (root / "a").exists() else []
        manifest = read_recording(root)
        if keep:
            assert files == ["cut.avi"] and len(read_frames(root / "a" / "cut.avi")) == 50
            assert manifest["sequences"][0]["complete"] is False
        else:
            # No partial file left behind, nor the label folder it made (train refuses an empty one).
            assert not (root / "a").exists() and manifest["sequences"] == []
            assert manifest["runs"][-1]["counters"]["discarded"] == 50


def test_a_video_being_written_is_hidden_until_its_episode_ends(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    f.ep("start", "e", 0, label="a")
    for seq in range(40):
        f.fr(seq, (seq + 1) * MS)
    f.wait(0.6)                                       # placed: the writer is open
    names = [p.name for p in (tmp_path / "a").iterdir()]
    assert names == [".e.part.avi"]
    with pytest.raises(Exception, match="no sequence|no action"):
        find_dataset(tmp_path, min_actions=1)         # nothing a trainer would read yet
    f.ep("end", "e", 50 * MS)
    f.wait(1.1)
    assert [p.name for p in (tmp_path / "a").iterdir()] == ["e.avi"]


def test_a_second_run_into_the_same_folder_overwrites_nothing(tmp_path: Path) -> None:
    for run in range(2):
        f = Feed(tmp_path)
        f.ep("start", "e", 0, label="a")
        for seq in range(3):
            f.fr(seq + 10 * run, (seq + 1) * MS)
        f.ep("end", "e", 10 * MS)
        f.wait(1.0)
        f.wait(1.0)
        f.rec.close()
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["e-1.avi", "e.avi"]
    assert np.array_equal(read_frames(tmp_path / "a" / "e-1.avi")[0], frame(10))
    # The manifest lists both runs' sequences, not only the last run's.
    manifest = read_recording(tmp_path)
    assert [s["path"] for s in manifest["sequences"]] == ["a/e.avi", "a/e-1.avi"]
    assert [r["counters"]["recorded"] for r in manifest["runs"]] == [3, 3]


def test_episode_messages_without_time_apply_where_they_arrive(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    f.fr(0, 1 * MS)
    f.ep("start", "e", None, label="a")   # after frame 0 in the stream
    f.fr(1, 2 * MS)
    f.fr(2, 3 * MS)
    f.ep("end", "e", None)                # after frame 2
    f.fr(3, 4 * MS)
    done = f.wait(1.0) + f.wait(1.0)
    assert (done[0]["first_seq"], done[0]["last_seq"]) == (1, 2)
    assert f.rec.counters["outside_episode"] == 2


@pytest.mark.parametrize("flags", [["--episodes", "0"], ["--duration", "-1"], ["--fps", "0"],
                                   ["--grace", "-0.1"]])
def test_bad_flags_are_one_clear_error(tmp_path: Path, capsys, flags: list[str]) -> None:
    from flexstate_service.cli import main

    assert main(["record", "-o", str(tmp_path / "out"), *flags]) == 2
    assert "--episodes, --duration and --fps must be > 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()        # refused before anything is written


def test_an_output_that_is_a_file_is_refused(tmp_path: Path, capsys) -> None:
    from flexstate_service.cli import main

    (tmp_path / "f").write_text("")
    assert main(["record", "-o", str(tmp_path / "f")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_a_start_ends_the_open_episode_and_a_repeated_start_is_refused(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    f.ep("start", "a", 0, label="x")
    f.fr(0, 1 * MS)
    assert not f.ep("start", "a", 0)               # the same start again: refused, as in the daemon
    f.fr(1, 3 * MS)
    assert f.ep("start", "b", 4 * MS, label="x")   # no end for "a": "b" supersedes it
    f.fr(2, 5 * MS)
    f.ep("end", "b", 6 * MS)
    done = f.wait(1.0) + f.wait(1.0)
    assert [(d["episode"], d["frames"], d["ended_by"]) for d in done] == [("a", 2, "superseded"),
                                                                         ("b", 1, "end")]
    assert f.rec.counters["control_rejected"] == 1


def test_a_start_of_the_open_id_stamped_later_begins_it_anew(tmp_path: Path) -> None:
    """The daemon's rule (Pipeline._apply): a start of the open episode's own id stamped later
    than the one that opened it is the sender beginning anew (a half-run example run again):
    the stale one ends, superseded; the same start again, or one not stamped later or not
    stamped at all, is refused (duplicate_start)."""
    said: list[str] = []
    f = Feed(tmp_path, say=said.append)
    assert f.ep("start", "a", 10 * MS, label="x")
    for seq in range(3):
        f.fr(seq, (11 + seq) * MS)
    assert f.ep("start", "a", 20 * MS, label="x")      # begun anew: 10 -> 20 ms
    for seq in range(5):                              # its numbering restarts
        f.fr(seq, (21 + seq) * MS)
    assert not f.ep("start", "a", 20 * MS)            # the same start again
    assert not f.ep("start", "a", 15 * MS)            # stamped before it
    assert not f.ep("start", "a", None)               # not stamped
    f.fr(5, 26 * MS)
    assert f.ep("end", "a", 30 * MS)
    done = f.wait(1.0) + f.wait(1.0)
    assert [(d["path"], d["frames"], d["ended_by"], d["first_seq"]) for d in done] == [
        ("x/a.avi", 3, "superseded", 0), ("x/a-1.avi", 6, "end", 0)]
    assert f.rec.counters["control_rejected"] == 3 and f.rec.counters["bad"] == 0
    assert sum("duplicate_start" in text for text in said) == 3
    assert np.array_equal(read_frames(tmp_path / "x" / "a-1.avi"), np.stack([frame(s) for s in range(6)]))


def test_an_attachment_too_big_for_a_frame_is_refused_before_it_is_decoded(tmp_path: Path) -> None:
    """The daemon's bound (wire.MAX_ATTACHMENT_BYTES), checked first: a 60 MB msgpack map
    decoded whole held the GIL for seconds. Valid metadata padded past the bound was taken,
    garbage past it was decoded (a "meta" error); both are now "attachment_size"."""
    import msgpack

    f = Feed(tmp_path)
    f.ep("start", "a", 0, label="x")
    padded = msgpack.packb({**wire.unpack(wire.frame_meta(1, 2 * MS, H, W)), "pad": b"\0" * 100_000})
    assert len(wire.frame_meta(0, 0, H, W)) < wire.MAX_ATTACHMENT_BYTES < len(padded)
    f.fr(0, 1 * MS)
    assert not f.rec.on_frame(frame(1).tobytes(), padded, f.now)
    assert not f.rec.on_frame(frame(1).tobytes(), b"\xc1" * (wire.MAX_ATTACHMENT_BYTES + 1), f.now)
    f.fr(2, 3 * MS)
    f.ep("end", "a", 4 * MS)
    done = f.wait(1.0)
    assert [(d["frames"], d["seq_gaps"]) for d in done] == [(2, 1)]
    assert f.rec.counters["bad_reasons"] == {"attachment_size": 2} and f.rec.counters["received"] == 4


def test_a_recorder_that_fell_behind_loses_nothing(tmp_path: Path) -> None:
    """Frames and messages wait with the time they arrived; the recorder gets to them 100 s
    later, a few at a time. Its horizon is the oldest frame still waiting, so the episode is
    not finished before its last frames are placed."""
    rec = Recorder(tmp_path, grace_s=0.5)
    frames, control = deque(), deque()
    control.append((0.0, wire.episode_msg("start", "late", 1 * MS, "a")))
    for seq in range(200):
        px = frame(seq)
        frames.append((0.001 * seq, px.tobytes(), wire.frame_meta(seq, (2 + seq) * MS, H, W)))
    control.append((0.2, wire.episode_msg("end", "late", 300 * MS)))
    now = 100.0
    while frames:
        rec.step(frames, control, now, 10)
        now += 0.01
    rec.step(frames, control, now + 5, 10)
    assert [k["frames"] for k in rec.kept] == [200]
    assert rec.counters["outside_episode"] == 0
    assert np.array_equal(read_frames(tmp_path / "a" / "late.avi"), np.stack([frame(s) for s in range(200)]))


def test_a_start_stamped_before_the_last_end_applies_after_it(tmp_path: Path) -> None:
    # The daemon takes episode messages in the order they come, each at the first frame
    # captured at or after its time: the frame at 9 ms belongs to "a", as it does there.
    f = Feed(tmp_path)
    f.ep("start", "a", 0, label="x")
    f.fr(0, 5 * MS)
    f.ep("end", "a", 10 * MS)
    f.ep("start", "b", 8 * MS, label="x")
    f.fr(1, 9 * MS)
    f.fr(2, 11 * MS)
    f.ep("end", "b", 20 * MS)
    done = f.wait(1.0) + f.wait(1.0)
    assert [(d["episode"], d["first_seq"], d["last_seq"]) for d in done] == [("a", 0, 1), ("b", 2, 2)]
    assert f.rec.counters["outside_episode"] == 0


def test_labels_keep_apart_when_their_names_are_changed(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    labels = ["pick up", "pick_up", "抓取", "放下", "recording.json", "recording.jsonl", "x" * 250]
    for i, label in enumerate(labels):
        f.ep("start", f"e{i}" * 60, (10 * i + 1) * MS, label=label)   # a 120-160 character id
        f.fr(i, (10 * i + 2) * MS)
        f.ep("end", f"e{i}" * 60, (10 * i + 3) * MS)
    f.wait(1.0)
    f.wait(1.0)
    folders = sorted(p.name for p in tmp_path.iterdir() if p.is_dir())
    assert len(folders) == len(labels)                # six labels, six training classes
    assert "pick_up" in folders and "抓取" in folders
    assert all(len(name.encode()) <= 100 for name in folders)
    manifest = read_recording(tmp_path)
    assert sorted(s["label"] for s in manifest["sequences"]) == sorted(labels)
    assert f.rec.counters["recorded"] == len(labels) and f.rec.counters["write_errors"] == 0


def test_a_video_that_cannot_be_written_loses_its_episode_only(tmp_path: Path) -> None:
    (tmp_path / "blocked").write_text("a file where the label's folder would go")
    f = Feed(tmp_path)
    f.ep("start", "e1", 1 * MS, label="blocked")
    for seq in range(40):
        f.fr(seq, (2 + seq) * MS)
    f.ep("end", "e1", 50 * MS)
    f.ep("start", "e2", 60 * MS, label="fine")
    f.fr(100, 61 * MS)
    f.ep("end", "e2", 70 * MS)
    done = f.wait(1.0) + f.wait(1.0)
    assert [d["episode"] for d in done] == ["e2"]
    c = f.rec.counters
    assert c["write_errors"] == 1 and c["discarded"] == 40 and c["recorded"] == 1


def test_slow_sources_get_their_rate(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    f.ep("start", "lapse", 0, label="a")
    f.fr(0, 1 * MS)
    f.fr(1, 300_000 * MS)            # one frame every 5 minutes
    f.ep("end", "lapse", 300_001 * MS)
    done = f.wait(1.0) + f.wait(1.0)
    assert done[0]["fps"] == pytest.approx(1 / 300, rel=1e-3) and done[0]["frames"] == 2


def test_a_folder_with_a_foreign_manifest_is_refused(tmp_path: Path) -> None:
    from flexstate.errors import FlexstateError

    (tmp_path / "recording.json").write_text("{not json")
    with pytest.raises(FlexstateError, match="record into another folder"):
        Recorder(tmp_path)
    assert (tmp_path / "recording.json").read_text() == "{not json"


def test_progress_says_what_is_going_on(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    f.ep("start", "done", 0, label="a")
    f.fr(0, 1 * MS)
    f.ep("end", "done", 2 * MS)
    f.ep("start", "going", 3 * MS, label="a")
    for seq in range(1, 4):
        f.fr(seq, (3 + seq) * MS)
    f.wait(1.0)
    f.wait(1.0)
    assert f.rec.progress() == ("recording: 4 frames received, 1 sequences written (1 frames); "
                                "episode 'going' open, 3 frames")


def test_a_frame_with_boolean_sides_is_rejected_and_the_episode_kept(tmp_path: Path) -> None:
    # shape [true, true] passed the int check (bool is an int) and the reshape then raised:
    # the recorder ended and its open episode was lost.
    f = Feed(tmp_path)
    f.ep("start", "e", 0, label="a")
    f.fr(0, 1 * MS)
    odd = wire.pack({"v": 1, "seq": 1, "t_capture_ns": 2 * MS, "shape": [True, True], "dtype": "uint8"})
    assert not f.rec.on_frame(b"\x07", odd, f.now)
    f.fr(2, 3 * MS)
    f.ep("end", "e", 10 * MS)
    f.wait(1.0)
    f.wait(1.0)
    assert f.rec.counters["bad_reasons"] == {"meta": 1}
    assert np.array_equal(read_frames(tmp_path / "a" / "e.avi"), np.stack([frame(0), frame(2)]))


def _episode_of_frames(f: Feed, name: str, seq0: int, t0_ns: int, n: int = 5, dt_s: float = 0.01) -> None:
    """An episode as a sender plays it: start, ``n`` frames ``dt_s`` apart (arrival and
    capture clocks advancing together), end."""
    f.ep("start", name, t0_ns, label="a")
    for k in range(n):
        f.fr(seq0 + k, t0_ns + k * int(dt_s * 1e9) + 1)
        f.wait(dt_s)
    f.ep("end", name, t0_ns + n * int(dt_s * 1e9) + 1)
    f.wait(dt_s)


@pytest.mark.parametrize("bad", ["start at 2**63-1", "frame in the future", "clock back 10 s"])
def test_one_bad_clock_stamp_costs_at_most_the_grace(tmp_path: Path, bad: str) -> None:
    """The daemon's rule: a message applies by the sender's clock, but never later than
    ``grace`` after it arrived. Before, a start stamped 2**63-1 became the floor of every
    later start, a frame from the future the time of every unstamped message, a clock
    stepped back put every later frame before its episode: nothing more was recorded."""
    f = Feed(tmp_path)
    t0 = 100 * 10**9
    _episode_of_frames(f, "before", 0, t0)
    if bad == "start at 2**63-1":
        f.ep("start", "odd", 2**63 - 1, label="a")
        for k in range(80):                  # 0.8 s of frames: the first 0.5 s before "odd" applies
            f.fr(10 + k, t0 + 10**9 + k * 10 * MS)
            f.wait(0.01)
        f.ep("end", "odd", t0 + 2 * 10**9)
        f.wait(0.01)
        t_next = t0 + 3 * 10**9
    elif bad == "frame in the future":
        f.fr(10, 2**62)                      # outside any episode
        f.wait(0.01)
        t_next = None                        # the next episode's messages carry no time
    else:
        t_next = t0 - 10 * 10**9             # the sender's clock stepped back 10 s
    f.wait(1.0)   # (frames sent within the grace of the last message go where the daemon puts them)
    if t_next is None:
        f.ep("start", "after", None, label="a")
        for k in range(5):
            f.fr(100 + k, t0 + 10**9 + k * 10 * MS)
            f.wait(0.01)
        f.ep("end", "after", None)
    else:
        _episode_of_frames(f, "after", 100, t_next)
    f.wait(1.0)
    f.wait(1.0)
    kept = {k["episode"]: k for k in f.rec.kept}
    assert kept["before"]["frames"] == 5 and kept["after"]["frames"] == 5
    assert (kept["after"]["first_seq"], kept["after"]["last_seq"]) == (100, 104)
    if bad == "start at 2**63-1":
        # Frames that came grace_s or more after the start are in it, the rest outside.
        assert 25 <= kept["odd"]["frames"] <= 35 and kept["odd"]["last_seq"] == 89
    assert f.rec.counters["bad"] == 0 and f.rec.counters["control_rejected"] == 0


def test_seq_gaps_count_per_episode_and_never_from_a_rejected_frame(tmp_path: Path) -> None:
    """A sender that restarts its numbering with each episode (which the README allows):
    the frames it lost are counted in the episode they were lost from; a frame rejected
    (another shape, outside every episode) with seq 2**63-1 hides nothing."""
    f = Feed(tmp_path)
    f.ep("start", "one", 1 * MS, label="a")
    for seq in (0, 1, 2, 3):
        f.fr(seq, (2 + seq) * MS)
    f.fr(2**63 - 1, 7 * MS, frame(0, (H + 1, W)))         # rejected: another shape
    for seq in (14, 15):                                   # 10 frames lost on the way
        f.fr(seq, (8 + seq) * MS)
    f.ep("end", "one", 30 * MS)
    f.fr(2**63 - 1, 35 * MS)                               # outside every episode
    f.ep("start", "two", 40 * MS, label="a")
    for seq in (0, 1, 5):                                  # numbering restarted; 3 lost
        f.fr(seq, (41 + seq) * MS)
    f.ep("end", "two", 50 * MS)
    f.wait(1.0)
    f.wait(1.0)
    assert [(k["episode"], k["seq_gaps"], k["frames"]) for k in f.rec.kept] == [("one", 10, 6), ("two", 3, 3)]
    assert f.rec.counters["bad_reasons"] == {"shape": 1} and f.rec.counters["outside_episode"] == 1


def test_a_finished_episode_appends_one_line_and_rewrites_nothing(tmp_path: Path) -> None:
    """The sequences go to recording.jsonl, one line each, appended: the lines already
    written stay as they are and the summary (recording.json) is not rewritten per episode
    (it was, whole: 135 ms at 10k episodes, 652 ms at 50k)."""
    f = Feed(tmp_path)
    f.rec.write_manifest()                        # what `flexstate record` does at its start
    summary = (tmp_path / "recording.json").stat()
    lines: list[bytes] = []
    for i in range(3):
        f.ep("start", f"e{i}", (10 * i + 1) * MS, label="a")
        f.fr(i, (10 * i + 2) * MS)
        f.ep("end", f"e{i}", (10 * i + 3) * MS)
        f.wait(1.0)
        now = (tmp_path / "recording.jsonl").read_bytes().splitlines(keepends=True)
        assert now[:len(lines)] == lines and len(now) == len(lines) + 1
        lines = now
        assert (tmp_path / "recording.json").stat().st_ino == summary.st_ino   # not replaced
    f.rec.close()
    got = read_recording(tmp_path)
    assert [s["episode"] for s in got["sequences"]] == ["e0", "e1", "e2"]
    assert got["runs"][-1]["counters"]["recorded"] == 3


def test_a_version_1_manifest_and_a_cut_line_are_carried_on(tmp_path: Path) -> None:
    old = {"v": 1, "sequences": [{"path": "a/old.avi", "episode": "old", "frames": 1}],
           "runs": [{"counters": {"recorded": 1}}]}
    (tmp_path / "recording.json").write_text(json.dumps(old))
    Recorder(tmp_path).close()                    # a run that recorded nothing, then crashed
    with open(tmp_path / "recording.jsonl", "ab") as fh:   # ... in the middle of a line
        fh.write(b'{"path": "a/cut')
    f = Feed(tmp_path)
    f.ep("start", "new", 1 * MS, label="a")
    f.fr(0, 2 * MS)
    f.ep("end", "new", 3 * MS)
    f.wait(1.0)
    f.rec.close()
    got = read_recording(tmp_path)
    assert [s["episode"] for s in got["sequences"]] == ["old", "new"]
    assert [r["counters"]["recorded"] for r in got["runs"]] == [1, 0, 1]
    assert read_recording(Recorder(tmp_path).root)["sequences"] == got["sequences"]   # not twice


# A full disk, for real: RLIMIT_FSIZE makes every write past the limit fail with EFBIG (SIGXFSZ
# ignored), as ENOSPC does on a full disk -- the OS refuses, not a stand-in of our code.
_LIMITED = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
"""

_FEED = _LIMITED + """
import numpy as np
from flexstate.errors import FlexstateError
from flexstate_clients import wire
from flexstate_clients.record import Recorder

rec = Recorder(sys.argv[2], grace_s=0.0, say=lambda text: print(text, flush=True))
rec.write_manifest()
t = 1000
for i, (n, h, w) in enumerate(eval(sys.argv[3])):
    rng = np.random.default_rng(i)
    try:
        rec.on_episode(wire.episode_msg("start", f"e{i}", t, "a"), float(i))
        for k in range(n):
            t += 1000
            rec.on_frame(rng.integers(0, 256, (h, w), dtype=np.uint8).tobytes(),
                         wire.frame_meta(k, t, h, w), float(i))
        rec.on_episode(wire.episode_msg("end", f"e{i}", t + 1), float(i))
        rec.poll(i + 0.5)
    except FlexstateError as exc:
        print("STOPPED", exc)
        break
rec.close()
print("COUNTERS", rec.counters["recorded"], rec.counters["discarded"], rec.counters["write_errors"])
"""


def _run_limited(script: str, limit: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", script, str(limit), *args], capture_output=True,
                          text=True, timeout=120)


def test_a_video_the_full_disk_cut_short_is_dropped_and_counted(tmp_path: Path) -> None:
    # 200 frames of 64x64 noise take 0.9 MB: cut at 200 kB, OpenCV says nothing and the old
    # recorder listed a video of 200 frames that decodes to 64. 40 frames of 24x32 fit.
    plan = [(200, 64, 64), (40, 24, 32)]
    proc = _run_limited(_FEED, 200_000, str(tmp_path), repr(plan))
    assert proc.returncode == 0, proc.stderr
    line = next(x for x in proc.stdout.splitlines() if "'e0': cannot write its video" in x)
    assert "its headers say" in line and "(a full disk?)" in line
    assert "COUNTERS 40 200 1" in proc.stdout
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["e1.avi"]   # no part left
    got = read_recording(tmp_path)
    assert [s["episode"] for s in got["sequences"]] == ["e1"]
    assert got["runs"][-1]["counters"]["write_errors"] == 1
    rng = np.random.default_rng(1)
    assert np.array_equal(read_frames(tmp_path / "a" / "e1.avi"),
                          np.stack([rng.integers(0, 256, (24, 32), dtype=np.uint8) for _ in range(40)]))


def test_a_manifest_the_full_disk_refuses_stops_the_recorder_in_one_line(tmp_path: Path) -> None:
    # One-frame 8x8 videos (6 kB) fit under 7 kB; the list of sequences outgrows it.
    proc = _run_limited(_FEED, 7000, str(tmp_path), repr([(1, 8, 8)] * 40))
    assert proc.returncode == 0, proc.stderr
    stopped = [x for x in proc.stdout.splitlines() if x.startswith("STOPPED")]
    assert len(stopped) == 1 and "recording.jsonl: cannot write the manifest (File too large)" in stopped[0]
    listed = read_recording(tmp_path)["sequences"]
    assert 5 < len(listed) < 40
    assert all(read_frames(tmp_path / s["path"]).shape == (1, 8, 8) for s in listed)


def test_record_says_so_in_one_line_when_it_cannot_write_its_manifest_at_all(tmp_path: Path) -> None:
    from flexstate_clients.zenoh_args import free_port

    script = _LIMITED + "from flexstate_service.cli import main\nsys.exit(main(sys.argv[2:]))"
    proc = _run_limited(script, 100, "record", "-o", str(tmp_path / "out"), "--mode", "peer",
                        "-l", f"tcp/127.0.0.1:{free_port()}", "--duration", "5",
                        "--cfg", "transport/shared_memory/enabled:false")   # shm is a file too
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("flexstate record: error: ")
    assert "recording.json: cannot write the manifest (File too large)" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_start_that_tells_the_sequence_name_names_the_video(tmp_path: Path) -> None:
    # The replay's episode ids (replay-1f2e-0-0, -0-1, ... -0-10) made the video names; the
    # start's optional `name` is the source's own ("fold-007"); without it, the id.
    f = Feed(tmp_path)
    for i, (episode, name) in enumerate([("replay-x-0-0", "fold-007"), ("replay-x-0-1", None),
                                         ("replay-x-0-2", "fold-007")]):
        msg = {"v": 1, "kind": "start", "episode": episode, "t_ns": (10 * i + 1) * MS, "label": "a"}
        if name is not None:
            msg["name"] = name
        assert f.rec.on_episode(wire.pack(msg), f.now)
        f.fr(i, (10 * i + 2) * MS)
        f.ep("end", episode, (10 * i + 3) * MS)
    f.wait(1.0)
    f.wait(1.0)
    assert [(k["path"], k["name"]) for k in f.rec.kept] == [
        ("a/fold-007.avi", "fold-007"), ("a/replay-x-0-1.avi", None), ("a/fold-007-1.avi", "fold-007")]
    assert not f.rec.on_episode(wire.pack({"v": 1, "kind": "start", "episode": "e", "name": ""}), f.now)


def test_record_over_zenoh_refuses_big_attachments_uncopied(tmp_path: Path) -> None:
    """``flexstate record`` as a process on a real Zenoh link: frames whose metadata is over
    wire.MAX_ATTACHMENT_BYTES (valid msgpack, padded to 1 MB) are counted as attachment_size
    and the episode around them is written whole."""
    import time

    import msgpack
    import zenoh

    from flexstate_clients.zenoh_args import free_port, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "flexstate_service.cli", "record", "-o", str(out),
                             "--mode", "peer", "-l", endpoint, "--episodes", "1", "--duration", "60",
                             "--prefix", "bigatt"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    keys = wire.Keys("bigatt")
    block = {"congestion_control": zenoh.CongestionControl.BLOCK}
    try:
        with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as s:
            t_end = time.monotonic() + 30
            while not any(r.ok is not None for r in s.liveliness().get(keys.recorder, timeout=0.5)):
                assert proc.poll() is None and time.monotonic() < t_end, proc.communicate()
                time.sleep(0.1)
            pub = s.declare_publisher(keys.frames, **block)
            s.put(keys.episode, wire.episode_msg("start", "big", time.time_ns(), "x"), **block)
            for seq in range(40):
                meta = wire.frame_meta(seq, time.time_ns(), H, W)
                if seq % 4 == 1:
                    meta = msgpack.packb({**wire.unpack(meta), "pad": b"\0" * 2**20})
                pub.put(frame(seq).tobytes(), attachment=meta)
            s.put(keys.episode, wire.episode_msg("end", "big", time.time_ns() + 1), **block)
            _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    got = read_recording(out)
    [entry] = got["sequences"]
    kept = [seq for seq in range(40) if seq % 4 != 1]
    assert entry["frames"] == 30 and entry["seq_gaps"] == 10
    assert got["runs"][-1]["counters"]["bad_reasons"] == {"attachment_size": 10}, got["runs"][-1]
    assert np.array_equal(read_frames(out / entry["path"]), np.stack([frame(seq) for seq in kept]))


def test_episodes_n_keeps_exactly_n_whatever_the_drain_at_the_stop_finishes(tmp_path: Path) -> None:
    """`record --episodes 3` stops after the third; the messages and frames still waiting are
    drained at the stop, which finished a fourth and a fifth (before: 4 or 5 written)."""
    f = Feed(tmp_path, max_episodes=3)
    t = 0
    for e in range(5):
        f.ep("start", f"e{e}", t * MS, label="a")
        for _ in range(12):
            t += 1
            f.fr(t, t * MS)
        t += 1
        f.ep("end", f"e{e}", t * MS)
        if e == 2:
            f.wait(0.6)                   # the first three finished: the loop would stop here
    assert len(f.rec.kept) == 3
    f.rec.close()                         # the drain: e3 and e4 end too
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == ["e0.avi", "e1.avi", "e2.avi"], names
    run = read_recording(tmp_path)["runs"][-1]["counters"]
    assert run["recorded"] == 36 and run["discarded"] == 24
    assert len(find_dataset(tmp_path, min_actions=1).sequences) == 3


def test_an_episode_cut_by_the_stop_leaves_no_empty_label_folder_beside_others(tmp_path: Path) -> None:
    f = Feed(tmp_path)
    f.ep("start", "whole", 0, label="a")
    for seq in range(40):
        f.fr(seq, (seq + 1) * MS)
    f.ep("end", "whole", 41 * MS)
    f.ep("start", "cut", 42 * MS, label="b")      # Ctrl-C in its middle
    for seq in range(40, 80):
        f.fr(seq, (seq + 3) * MS)
    f.wait(0.6)
    assert (tmp_path / "b").is_dir()               # its video was being written
    f.rec.close()
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["a"]
    assert find_dataset(tmp_path, min_actions=1).actions == ("a",)   # before: "b: holds no sequence"
