"""The wire contract between the daemon and its clients: key expressions and messages.

One place for both sides. Every payload is a msgpack map carrying the schema version ``v``;
it travels with encoding ``application/msgpack`` and the schema name below. Frames are the
exception: raw 8-bit pixels as the payload, their metadata as a msgpack attachment.

Times are integer nanoseconds since the Unix epoch (``time.time_ns()``); frame numbers count
the *source's* frames (every camera frame), so they mean the same at any stride.

Messages (fields every version-1 message carries):

- frame (``<prefix>/<cam>/frames``, to the daemon): payload = H*W uint8 pixels, row-major;
  attachment = msgpack ``{v, seq, t_capture_ns, shape: [H, W], dtype: "uint8"}``.
- episode (``<prefix>/<cam>/episode``, to the daemon): ``{v, kind: "start"|"end", episode, t_ns,
  label?}``.
- belief (``<prefix>/<cam>/belief``, every processed frame; also the queryable's answer):
  ``{v, cam, episode, frame, seq, t_capture_ns, t_publish_ns, missing, map_state,
  state_posterior: [R], actions: [A], log_likelihood: [A], posterior: [A],
  decision: null | {action, probability, frame}}``.
- decision (``<prefix>/<cam>/decision``): ``{v, cam, episode, kind: "early"|"final", action,
  probability, posterior: {action: p}, frame, n_processed, t_capture_ns, t_publish_ns,
  latency_ms, label?}``; ``latency_ms`` = publish time - capture time of the deciding frame.
- status (``<prefix>/<cam>/status``, queryable): ``{v, cam, uptime_s, model_id, actions, config,
  source, episode, counters: {received, decimated, dropped, bad, processed, published,
  outside_episode, episodes, decisions, control_rejected}}``.
"""

from __future__ import annotations

from typing import Any

import msgpack

__all__ = [
    "VERSION",
    "DEFAULT_PREFIX",
    "DEFAULT_CAM",
    "SCHEMA_FRAME",
    "SCHEMA_EPISODE",
    "SCHEMA_BELIEF",
    "SCHEMA_DECISION",
    "SCHEMA_STATUS",
    "WireError",
    "Keys",
    "pack",
    "unpack",
    "frame_meta",
    "check_frame_meta",
    "episode_msg",
    "check_episode_msg",
]

VERSION = 1
DEFAULT_PREFIX = "flexstate"
DEFAULT_CAM = "cam0"

SCHEMA_FRAME = "flexstate.frame.v1"
SCHEMA_EPISODE = "flexstate.episode.v1"
SCHEMA_BELIEF = "flexstate.belief.v1"
SCHEMA_DECISION = "flexstate.decision.v1"
SCHEMA_STATUS = "flexstate.status.v1"

MAX_FRAME_SIDE = 4096


class WireError(ValueError):
    """A message that does not follow the contract. The text says which field and why."""


class Keys:
    """Key expressions for one camera: ``<prefix>/<cam>/<what>``."""

    def __init__(self, prefix: str = DEFAULT_PREFIX, cam: str = DEFAULT_CAM) -> None:
        for name, value in (("prefix", prefix), ("cam", cam)):
            if not value or any(c in value for c in "*$?#") or value.startswith("/") or value.endswith("/"):
                raise WireError(f"{name}={value!r}: must be a non-empty key expression without wildcards")
        if "/" in cam:
            raise WireError(f"cam={cam!r}: a camera id is one key chunk (no '/')")
        self.prefix = prefix
        self.cam = cam
        base = f"{prefix}/{cam}"
        self.frames = f"{base}/frames"
        self.episode = f"{base}/episode"
        self.belief = f"{base}/belief"
        self.decision = f"{base}/decision"
        self.status = f"{base}/status"
        self.alive = f"{base}/alive"

    @staticmethod
    def any_cam(prefix: str, what: str) -> str:
        """A key expression for ``what`` on every camera under ``prefix``."""
        return f"{prefix}/*/{what}"


def pack(msg: dict[str, Any]) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def unpack(data: bytes | bytearray | memoryview, schema: str = "message") -> dict[str, Any]:
    """Decode a msgpack map and check its version; raise WireError otherwise."""
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError(f"{schema}: undecodable payload ({type(exc).__name__}: {exc})") from None
    if not isinstance(msg, dict):
        raise WireError(f"{schema}: expected a msgpack map, got {type(msg).__name__}")
    if msg.get("v") != VERSION:
        raise WireError(f"{schema}: schema version v={msg.get('v')!r}, this build speaks v={VERSION}")
    return msg


def frame_meta(seq: int, t_capture_ns: int, height: int, width: int) -> bytes:
    """The attachment of a frame sample: its payload is ``height*width`` raw uint8 pixels."""
    return pack({"v": VERSION, "seq": int(seq), "t_capture_ns": int(t_capture_ns),
                 "shape": [int(height), int(width)], "dtype": "uint8"})


def check_frame_meta(attachment: bytes | None, payload_len: int) -> dict[str, Any]:
    """Validate a frame's metadata against its payload; return the metadata map."""
    if attachment is None:
        raise WireError("frame: no attachment (metadata with seq, t_capture_ns, shape)")
    meta = unpack(attachment, SCHEMA_FRAME)
    seq, t, shape, dtype = meta.get("seq"), meta.get("t_capture_ns"), meta.get("shape"), meta.get("dtype")
    if not isinstance(seq, int) or seq < 0:
        raise WireError(f"frame: seq={seq!r} must be a non-negative integer")
    if not isinstance(t, int):
        raise WireError(f"frame: t_capture_ns={t!r} must be an integer")
    if (not isinstance(shape, list) or len(shape) != 2
            or not all(isinstance(s, int) and 0 < s <= MAX_FRAME_SIDE for s in shape)):
        raise WireError(f"frame: shape={shape!r} must be [height, width] with sides in 1..{MAX_FRAME_SIDE}")
    if dtype != "uint8":
        raise WireError(f"frame: dtype={dtype!r}, only 8-bit grey ('uint8') frames are accepted")
    if payload_len != shape[0] * shape[1]:
        raise WireError(f"frame: payload of {payload_len} bytes does not match shape {shape} "
                        f"({shape[0] * shape[1]} bytes)")
    return meta


def episode_msg(kind: str, episode: str, t_ns: int, label: str | None = None) -> bytes:
    """A control message: ``kind`` is ``start`` or ``end``; ``label`` is optional ground truth."""
    msg: dict[str, Any] = {"v": VERSION, "kind": kind, "episode": str(episode), "t_ns": int(t_ns)}
    if label is not None:
        msg["label"] = str(label)
    return pack(msg)


def check_episode_msg(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    msg = unpack(data, SCHEMA_EPISODE)
    if msg.get("kind") not in ("start", "end"):
        raise WireError(f"episode: kind={msg.get('kind')!r} must be 'start' or 'end'")
    ep = msg.get("episode")
    if not isinstance(ep, str) or not ep or len(ep) > 256:
        raise WireError(f"episode: episode={ep!r} must be a non-empty string of at most 256 characters")
    label = msg.get("label")
    if label is not None and not isinstance(label, str):
        raise WireError(f"episode: label={label!r} must be a string")
    return msg
