"""The preview encoder and its tap on the daemon's Ingest (service/flexstate_service/preview.py)."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest
import zenoh
from synthetic import SHAPE, ellipse_sequence, train_tiny_flex_model, train_tiny_model

from flexstate.config import FeatureConfig
from flexstate.methods.method import episode_overlay
from flexstate.methods.paper.features import frame_key_points
from flexstate_clients import wire
from flexstate_clients.zenoh_args import free_port, zenoh_config
from flexstate_service.ingest import Ingest, IngestCounters
from flexstate_service.preview import (
    PreviewEncoder,
    PreviewIngest,
    PreviewTap,
    pack_mask,
    unpack_mask,
    with_preview,
)
from flexstate_service.ring import FrameRing

CFG = FeatureConfig(n_keypoints=64, min_edge_points=16)


def ellipse(shape: tuple[int, int] = (256, 256), angle: float = 20.0) -> np.ndarray:
    h, w = shape
    f = np.full(shape, 30, np.uint8)
    cv2.ellipse(f, (w // 2, h // 2), (w // 4, h // 6), angle, 0, 360, 210, -1)
    return f


def test_a_preview_is_the_frame_downscaled_with_the_models_key_points() -> None:
    frame = ellipse()
    msg = PreviewEncoder("cam0", CFG, seed=5).encode(frame, seq=7, t_capture_ns=123)
    back = wire.check_preview(wire.pack(msg))
    assert (back["cam"], back["seq"], back["t_capture_ns"], back["format"]) == ("cam0", 7, 123, "jpeg")
    assert back["size"] == [128, 128] and back["frame_shape"] == [256, 256]
    img = cv2.imdecode(np.frombuffer(back["image"], np.uint8), cv2.IMREAD_GRAYSCALE)
    want = cv2.resize(frame, (128, 128), interpolation=cv2.INTER_AREA)
    assert img.shape == (128, 128) and np.abs(img.astype(int) - want).mean() < 3.0
    # The points are the ones the paper's key-point sampling takes (same draw from the rng),
    # in the frame's coordinates, each on an edge of the ellipse, inside the roi.
    kp = frame_key_points(frame, CFG, np.random.default_rng(5))
    assert kp is not None
    assert back["points"] == np.rint(kp).astype(int).tolist()
    pts = np.array(back["points"])
    x0, y0, x1, y1 = back["roi"]
    assert (x0, y0, x1, y1) == (pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max())
    inside = cv2.erode((frame > 120).astype(np.uint8), np.ones((7, 7), np.uint8))
    outside = cv2.erode((frame <= 120).astype(np.uint8), np.ones((7, 7), np.uint8))
    assert not inside[pts[:, 1], pts[:, 0]].any() and not outside[pts[:, 1], pts[:, 0]].any()


def test_a_frame_without_edges_has_no_points_and_other_shapes_keep_their_aspect() -> None:
    enc = PreviewEncoder("c", CFG, fmt="png")
    msg = enc.encode(np.zeros((64, 96), np.uint8), 0, 0)
    assert msg["points"] == [] and msg["roi"] is None
    assert msg["size"] == [64, 96]                 # smaller than the preview side: not scaled up
    tall = enc.encode(ellipse((512, 300)), 1, 1)
    assert tall["size"] == [128, 75] and tall["frame_shape"] == [512, 300]
    img = cv2.imdecode(np.frombuffer(tall["image"], np.uint8), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(img, cv2.resize(ellipse((512, 300)), (75, 128), interpolation=cv2.INTER_AREA))  # PNG: lossless


@pytest.mark.parametrize("bad", [
    {"format": "gif"}, {"image": b""}, {"image": b"x" * (wire.MAX_PREVIEW_BYTES + 1)},
    {"size": [0, 5]}, {"size": [True, 4]}, {"points": [[1, 2, 3]]}, {"points": [[1.5, 2]]},
    {"roi": [1, 2, 3]}, {"seq": -1.0}, {"v": 2},
])
def test_check_preview_refuses_what_breaks_the_contract(bad: dict) -> None:
    msg = PreviewEncoder("c", CFG).encode(ellipse((64, 64)), 0, 0)
    with pytest.raises(wire.WireError):
        wire.check_preview(wire.pack({**msg, **bad}))


def test_the_tap_takes_at_most_one_frame_a_period_and_none_while_the_encoder_is_busy() -> None:
    ring = FrameRing(8, (64, 64))
    counters = IngestCounters()
    tap = PreviewTap(ring, PreviewEncoder("c", CFG), hz=0.001)    # one frame, then 1000 s of nothing
    ingest = PreviewIngest(ring, counters, tap)
    tap._publish = lambda packed: None      # started (without the encoder thread): frames may be taken
    assert ingest.offer_frame(ellipse((64, 64)), 10, 1000)
    assert tap._busy and tap._seq == 10 and np.array_equal(tap._frame, ellipse((64, 64)))
    assert ingest.offer_frame(np.zeros((64, 64), np.uint8), 11, 2000)
    assert tap._seq == 10                   # not due, and the encoder owns the buffer
    tap._busy, tap._next_ns = False, 0
    assert not ingest.offer_frame(np.zeros((32, 32), np.uint8), 12, 3000)   # rejected: no preview of it
    assert tap._seq == 10 and not tap._busy
    assert counters.received == 3 and counters.bad == {"shape": 1} and ring.pending() == 2


def test_with_preview_is_the_plain_ingest_at_zero_hz() -> None:
    ring, counters = FrameRing(4, (8, 8)), IngestCounters()
    ingest = Ingest(ring, counters)
    assert with_preview(ingest, None, "c", 0) == (ingest, None)
    tapped, tap = with_preview(ingest, None, "c", 15.0)
    assert isinstance(tapped, PreviewIngest) and tap is not None
    assert tapped.ring is ring and tapped.counters is counters and tap.period_ns == int(1e9 / 15)


def test_previews_go_out_over_zenoh_from_the_encoder_thread() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = wire.Keys("fsttest", "cam9")
    ring = FrameRing(16, (64, 64))
    tap = PreviewTap(ring, PreviewEncoder("cam9", CFG), hz=1000.0)
    ingest = PreviewIngest(ring, IngestCounters(), tap)
    got: list[dict] = []
    arrived = threading.Event()

    def on_preview(sample: zenoh.Sample) -> None:
        got.append(wire.check_preview(sample.payload.to_bytes()))
        arrived.set()

    with zenoh.open(zenoh_config(None, role="server", listen=[endpoint])) as daemon_side, \
            zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as viewer:
        sub = viewer.declare_subscriber(keys.preview, on_preview)
        tap.start(daemon_side, keys)
        try:
            t_end = time.monotonic() + 30
            seq = 0
            while not arrived.is_set() and time.monotonic() < t_end:   # until the route is up
                ingest.offer_frame(ellipse((64, 64), angle=seq), seq, 1000 + seq)
                ring.release(ring.pending())
                seq += 1
                arrived.wait(0.05)
        finally:
            tap.stop()
            sub.undeclare()
    assert got, "no preview arrived in 30 s"
    p = got[0]
    assert p["cam"] == "cam9" and p["frame_shape"] == [64, 64] and p["t_capture_ns"] == 1000 + p["seq"]
    assert 0 < len(p["points"]) <= CFG.n_keypoints
    assert tap.published >= len(got) and tap.errors == 0


def test_preview_hz_is_a_serve_setting_checked_like_the_others(tmp_path) -> None:
    from flexstate.errors import ConfigError
    from flexstate_service.config import ServiceConfig, load_config
    from flexstate_service.serve import add_arguments

    assert ServiceConfig().preview_hz == 15.0
    toml = tmp_path / "serve.toml"
    toml.write_text("preview_hz = 5\n")
    assert load_config(toml).preview_hz == 5
    import argparse
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--preview-hz", "0"])
    assert load_config(toml, preview_hz=args.preview_hz).preview_hz == 0    # the flag over the file
    for bad in (-1, 1001, "x", True, float("nan")):
        with pytest.raises(ConfigError, match="preview_hz"):
            ServiceConfig(preview_hz=bad)


# -- the overlay: the method's masks, bit-packed in the preview ----------------------------
def test_pack_mask_is_one_bit_a_cell_and_unpacks_to_the_same_masks() -> None:
    rng = np.random.default_rng(3)
    layers = {"change": rng.random((64, 64)) > 0.7, "bright": rng.random((64, 64)) > 0.4}
    m = pack_mask(layers)
    assert m["size"] == [64, 64] and m["layers"] == ["change", "bright"] and len(m["bits"]) == 1024
    back = unpack_mask(m)
    assert list(back) == ["change", "bright"]
    assert all(np.array_equal(back[k], layers[k]) for k in layers)
    # Bit order: row-major, most significant bit first (what the page's JavaScript reads).
    one = np.zeros((3, 5), bool)
    one[0, 1] = one[2, 4] = True
    assert pack_mask({"x": one})["bits"] == bytes([0b01000000, 0b00000010])
    # Larger masks are reduced to 64 cells a side; more than 4 layers are refused.
    big = pack_mask({"a": np.ones((256, 128), bool)})
    assert big["size"] == [64, 32] and unpack_mask(big)["a"].all()
    with pytest.raises(ValueError):
        pack_mask({str(i): one for i in range(5)})


def test_a_flex_readers_masks_travel_in_the_preview_and_the_paper_reader_has_none() -> None:
    frames = ellipse_sequence("widen", 12, seed=1)
    assert frames.shape[1:] == SHAPE
    flex = train_tiny_flex_model()
    reader = flex.new_episode()
    assert episode_overlay(reader, frames[0]) is None          # no background before the first frame
    ev, missing = reader.evidence(frames[:8])
    for j in range(8):
        reader.step(ev[j], j * flex.stride)
    masks = episode_overlay(reader, frames[8])
    assert masks is not None and list(masks) == ["change", flex.polarity]
    want = reader.tracker.mask_images(frames[8])
    assert all(np.array_equal(masks[k], w) for k, w in zip(masks, want, strict=True))
    assert masks["change"].shape == (64, 64) and masks["change"].any()
    msg = wire.check_preview(wire.pack(PreviewEncoder("c", CFG).encode(frames[8], 8, 0, masks)))
    assert all(np.array_equal(unpack_mask(msg["mask"])[k], masks[k]) for k in masks)
    assert len(wire.pack(msg)) < len(msg["image"]) + 2048        # the mask adds ~1 KiB
    assert episode_overlay(train_tiny_model().new_episode(0), frames[8]) is None
    with pytest.raises(ValueError):                             # a method breaking the bounds
        episode_overlay(type("R", (), {"overlay": lambda self, f: {"a": np.ones((65, 65), bool)}})(), frames[0])


def test_the_tap_asks_the_open_episodes_reader_and_a_failing_overlay_keeps_the_preview() -> None:
    ring = FrameRing(4, (64, 64))
    tap = PreviewTap(ring, PreviewEncoder("c", CFG), hz=1000.0)
    sent: list[dict] = []
    tap._publish = lambda packed: sent.append(wire.check_preview(packed))
    tap._frame[:] = ellipse((64, 64))

    class Reader:
        def __init__(self, fail: bool) -> None:
            self.fail = fail

        def overlay(self, frame: np.ndarray) -> dict[str, np.ndarray]:
            if self.fail:
                raise RuntimeError("boom")
            return {"object": frame[::4, ::4] > 120}

    for reader_of in (None, lambda: None, lambda: Reader(False), lambda: Reader(True)):
        tap._reader = reader_of
        tap._busy = True
        tap._encode_and_publish()
    assert len(sent) == 4 and not tap._busy and tap.errors == 0 and tap.overlay_errors == 1
    assert [("mask" in m) for m in sent] == [False, False, True, False]
    assert np.array_equal(unpack_mask(sent[2]["mask"])["object"], ellipse((64, 64))[::4, ::4] > 120)


@pytest.mark.parametrize("bad", [
    "x", {"size": [65, 64], "layers": ["a"], "bits": b"\0" * 520}, {"size": [8, 8], "layers": [], "bits": b""},
    {"size": [8, 8], "layers": ["a"] * 5, "bits": b"\0" * 40}, {"size": [8, 8], "layers": ["a"], "bits": b"\0" * 9},
    {"size": [8, 8], "layers": [1], "bits": b"\0" * 8}, {"size": [8, 8], "layers": ["a"], "bits": "x" * 8},
])
def test_check_preview_refuses_a_mask_that_breaks_the_contract(bad: object) -> None:
    msg = PreviewEncoder("c", CFG).encode(ellipse((64, 64)), 0, 0)
    wire.check_preview(wire.pack({**msg, "mask": None}))
    with pytest.raises(wire.WireError, match="mask"):
        wire.check_preview(wire.pack({**msg, "mask": bad}))
