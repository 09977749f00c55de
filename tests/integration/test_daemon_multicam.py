"""One daemon process serving two cameras (``serve --cam cam0,cam1``): each camera's frames,
episodes, beliefs, decisions, counters and status on its own keys, a bad frame on one camera
invisible to the other, and a single camera's answers unchanged by a second one beside it.
The test session plays both cameras and the controller, interleaving their frames."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh
from daemon_helpers import Collector, ellipse_sequence

from flexstate.io.persist import load_model
from flexstate_clients import wire
from flexstate_clients.wire import Keys

N_FRAMES = 40
CAMS = ("cam0", "cam1")


def offline(model, frames: np.ndarray):
    """What the daemon must say about one episode (as tests/integration/test_daemon_stream.py)."""
    return model.classify_frames(frames[:: model.config.stride], rng=np.random.default_rng(model.config.seed))


@pytest.fixture
def two_cam_daemon(daemon_factory):
    # The helper waits for cam0's status; the later --cam wins over its own --cam cam0.
    return daemon_factory("--cam", ",".join(CAMS))


@pytest.fixture(params=[(), ("--busy-poll",), ("--thread-per-camera",)],
                ids=["sleeping", "busy-poll", "thread-per-camera"])
def either_daemon(request, daemon_factory):
    """The one pipeline thread serving both cameras, waiting for frames in short sleeps (the
    default) or spinning (--busy-poll); or the old way kept to measure against, a pipeline
    thread per camera (--thread-per-camera)."""
    return daemon_factory("--cam", ",".join(CAMS), *request.param)


def _status(session, keys: Keys) -> dict:
    for reply in session.get(keys.status, timeout=3):
        if reply.ok is not None:
            return wire.check_status(reply.ok.payload.to_bytes())
    raise AssertionError(f"no status from {keys.status}")


def _wait_idle(session, keys: Keys, received: int | None = None, timeout: float = 10.0) -> dict:
    """Status once nothing is pending (and, given ``received``, that many frames came)."""
    def busy(st: dict) -> bool:
        c = st["counters"]
        return bool(c["pending"]) or (received is not None and c["received"] < received)

    t_end = time.monotonic() + timeout
    st = _status(session, keys)
    while busy(st) and time.monotonic() < t_end:
        time.sleep(0.05)
        st = _status(session, keys)
    return st


def test_two_cameras_in_one_process_each_on_its_own_keys(either_daemon) -> None:
    daemon = either_daemon
    model = load_model(daemon.model_path)
    keys = {cam: Keys(daemon.prefix, cam) for cam in CAMS}
    # Both cameras see the same first episode (their answers must be equal: no shared state),
    # then each its own second one, of different actions.
    plan = {"cam0": [("same", "widen", 601), ("c0-b", "widen", 602)],
            "cam1": [("same", "widen", 601), ("c1-b", "heighten", 603)]}
    cols = {cam: Collector() for cam in CAMS}
    block = dict(congestion_control=zenoh.CongestionControl.BLOCK)
    sent = dict.fromkeys(CAMS, 0)
    with daemon.session() as s:
        subs = [sub for cam in CAMS for sub in cols[cam].subscribe(s, keys[cam])]
        pubs = {cam: s.declare_publisher(keys[cam].frames, **block) for cam in CAMS}
        for cam in CAMS:
            _status(s, keys[cam])   # answered after our declarations were seen
        tokens = sorted(str(r.ok.key_expr) for r in s.liveliness().get(f"{daemon.prefix}/*/alive", timeout=2)
                        if r.ok is not None)
        seq = dict.fromkeys(CAMS, 0)
        for k in range(2):
            seqs = {cam: ellipse_sequence(plan[cam][k][1], N_FRAMES, seed=plan[cam][k][2]) for cam in CAMS}
            for cam in CAMS:
                ep, action, _ = plan[cam][k]
                s.put(keys[cam].episode, wire.episode_msg("start", ep, time.time_ns(), action), **block)
            for i in range(N_FRAMES):
                for cam in CAMS:   # interleaved, as two live cameras
                    f = seqs[cam][i]
                    pubs[cam].put(f.tobytes(), attachment=wire.frame_meta(seq[cam], time.time_ns(), *f.shape))
                    seq[cam] += 1
                    sent[cam] += 1
                if k == 0 and i == N_FRAMES // 2:
                    # cam1's bad frames: a payload of the wrong size and undecodable metadata.
                    pubs["cam1"].put(b"\x00" * 17, attachment=wire.frame_meta(seq["cam1"], time.time_ns(), 1, 17))
                    pubs["cam1"].put(f.tobytes(), attachment=b"\xc1not msgpack")
                    sent["cam1"] += 2
            for cam in CAMS:
                ep, action, _ = plan[cam][k]
                s.put(keys[cam].episode, wire.episode_msg("end", ep, time.time_ns(), action), **block)
        for cam in CAMS:
            for ep, _, _ in plan[cam]:
                assert cols[cam].wait_final(ep) is not None, daemon.log()[-3000:]
        st = {cam: _wait_idle(s, keys[cam], sent[cam]) for cam in CAMS}
        for sub in subs:
            sub.undeclare()

    assert tokens == [f"{daemon.prefix}/{cam}/alive" for cam in CAMS]
    n_proc = len(range(0, N_FRAMES, model.config.stride))
    for cam in CAMS:
        col, c = cols[cam], st[cam]["counters"]
        assert not col.errors
        # Each camera's messages on its own keys, naming it, and only its own episodes.
        assert {b["cam"] for b in col.beliefs} == {d["cam"] for d in col.decisions} == {cam}
        assert {d["episode"] for d in col.decisions} == {ep for ep, _, _ in plan[cam]}
        for ep, action, seed in plan[cam]:
            want = offline(model, ellipse_sequence(action, N_FRAMES, seed=seed))
            beliefs = col.beliefs_of(ep)
            assert [b["n_processed"] for b in beliefs] == list(range(1, n_proc + 1))
            np.testing.assert_allclose([b["posterior"] for b in beliefs], want.trace, rtol=1e-9, atol=1e-12)
            final = col.final(ep)
            assert final["action"] == want.action == action and final["reason"] == "end"
        # Status per camera, and its counters add up: every frame sent is accounted for.
        assert st[cam]["cam"] == cam and st[cam]["source"]["frames"] == sent[cam]
        assert c["received"] == sent[cam] and c["pending"] == 0
        assert sent[cam] == c["processed"] + c["decimated"] + c["dropped"] + c["bad"] + c["outside_episode"]
        assert c["processed"] == 2 * n_proc and c["episodes"] == 2 and c["decisions"] >= 2
        assert c["seq_gaps"] == 0
    # cam1's bad frames are cam1's alone.
    assert st["cam1"]["counters"]["bad_reasons"] == {"size": 1, "wire": 1}
    assert st["cam0"]["counters"]["bad"] == 0 and st["cam0"]["counters"]["bad_reasons"] == {}
    # The same episode on both cameras: the same beliefs, frame for frame (to rounding: how
    # frames fall into batches depends on when they came, and BLAS may sum a batch of 3 and
    # one of 8 in another order).
    same = [[b["posterior"] for b in cols[cam].beliefs_of("same")] for cam in CAMS]
    assert len(same[0]) == len(same[1]) == n_proc
    np.testing.assert_allclose(same[0], same[1], rtol=1e-12, atol=1e-15)
    assert st["cam0"]["config"]["cam"] == "cam0,cam1"


def test_sigterm_ends_every_cameras_open_episode(two_cam_daemon) -> None:
    """A shutdown says the final word on each camera: its open episode's final decision,
    reason shutdown, on its own keys; exit 0."""
    daemon = two_cam_daemon
    keys = {cam: Keys(daemon.prefix, cam) for cam in CAMS}
    cols = {cam: Collector() for cam in CAMS}
    block = dict(congestion_control=zenoh.CongestionControl.BLOCK)
    with daemon.session() as s:
        subs = [sub for cam in CAMS for sub in cols[cam].subscribe(s, keys[cam])]
        for cam in CAMS:
            _status(s, keys[cam])
        frames = ellipse_sequence("widen", 12, seed=7)
        for cam in CAMS:
            s.put(keys[cam].episode, wire.episode_msg("start", f"open-{cam}", time.time_ns()), **block)
            pub = s.declare_publisher(keys[cam].frames, **block)
            for i, f in enumerate(frames):
                pub.put(f.tobytes(), attachment=wire.frame_meta(i, time.time_ns(), *f.shape))
            pub.undeclare()
        for cam in CAMS:
            st = _wait_idle(s, keys[cam], len(frames))
            assert st["episode"] is not None and st["episode"]["id"] == f"open-{cam}" and st["counters"]["received"] == len(frames)
        assert daemon.stop() == 0
        for cam in CAMS:
            final = cols[cam].wait_final(f"open-{cam}", timeout=5)
            assert final is not None and final["reason"] == "shutdown" and final["cam"] == cam, daemon.log()[-2000:]
        for sub in subs:
            sub.undeclare()
    for cam in CAMS:
        assert {d["episode"] for d in cols[cam].decisions} == {f"open-{cam}"}
