"""The wire contract between the daemon and its clients: key expressions and messages.

One place for both sides. Every payload is a msgpack map carrying the schema version ``v``;
it travels with encoding ``application/msgpack`` and the schema name below. Frames are the
exception: raw 8-bit pixels as the payload, their metadata as a msgpack attachment.

Times are integer nanoseconds since the Unix epoch (``time.time_ns()``); frame numbers count
the *source's* frames (every camera frame), so they mean the same at any stride. Every map,
nested ones too, has string keys (msgpack also carries bytes keys, which JSON cannot), and a
boolean is never an integer or a probability (msgpack has both types; Python's bool is an int).
Probabilities, latencies and uptimes are finite (NaN and infinities are refused: JSON has
neither, and the live view must show every camera), times are integers in 0..2**63-1; only a
log-likelihood may be -inf.

Messages (fields every version-1 message carries):

- frame (``<prefix>/<cam>/frames``, to the daemon): payload = H*W uint8 pixels, row-major;
  attachment = msgpack ``{v, seq, t_capture_ns, shape: [H, W], dtype: "uint8"}``, at most
  ``MAX_ATTACHMENT_BYTES`` (4096) bytes.
- episode (``<prefix>/<cam>/episode``, to the daemon): ``{v, kind: "start"|"end", episode, t_ns?,
  label?, name?}``; ``name`` (optional, 1-256 characters, added in version 1 and ignored by
  the daemon) is the sender's name for the sequence (``replay`` sends the video's file name
  without its suffix): ``flexstate record`` names the video by it instead of by the id.
- outcome (``<prefix>/<cam>/outcome``, to the daemon, for on-line learning): ``{v, episode,
  label, t_ns?}``: the ground truth of an episode that is open or recently ended (the robot
  controller knows, a second after the fold, whether it worked); ``episode`` and ``label``
  1-256 characters, ``t_ns`` (optional) when the sender learnt it.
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
- preview (``<prefix>/<cam>/preview``, at most ``--preview-hz`` a second, for ``flexstate
  view``): ``{v, cam, seq, t_capture_ns, t_publish_ns, format: "jpeg"|"png", image: bytes,
  size: [h, w], frame_shape: [H, W], points: [[x, y], ...], roi: null|[x0, y0, x1, y1]}``;
  points in the frame's pixels (empty: too few edges), the image downscaled to ``size``.
  Optional ``mask: null | {size: [h, w], layers: [name, ...], bits: bytes}``: what the
  method's episode reader sees of the object (``flex``: ``change`` and ``bright``/``dark``,
  64x64), at most 64 cells a side and 4 layers, each covering the whole frame; ``bits`` =
  the layers' cells one bit each, layer after layer, row-major, most significant bit first
  (numpy's ``packbits`` of the (layers, h, w) array), ``ceil(layers*h*w/8)`` bytes (1 KiB
  for two 64x64 layers). Absent or null: the method has no overlay (``paper``) or none yet.

Additions the daemon makes (version 1, additive; readers ignore fields they do not know):

- belief also carries ``t_receive_ns`` (when the daemon took the frame in) and
  ``n_processed`` (processed frames of this episode, this one included).
- belief and the final decision also carry ``unknown_reason`` = ``"novel_scene"`` when the
  episode's first frames showed a scene unlike every scene the model knows: no early decision
  comes (the belief's ``novel`` is true), the final answer still does.
- decision also carries ``first_frame`` (source frame number of the episode's first frame,
  so ``frame - first_frame`` is the frame within the sequence) and ``reason``: why it was
  published: ``"early"`` for the early rule; for a final one ``"end"`` (an end message),
  ``"superseded"`` (a new start while it was open), ``"max_length"``, ``"stillness"``,
  ``"source_end"`` (a file pass ended), ``"shutdown"`` (SIGINT/SIGTERM). A final decision of an
  episode with no processed frame has ``action``, ``probability`` and ``frame`` = null,
  ``posterior`` = {} and ``n_processed`` = 0.
- status also carries ``learning``: ``{enabled: false}``, or with ``serve --learn`` the
  learner's counts (``outcomes``, ``learnt``, ``rejected`` and ``rejected_reasons``,
  ``expired``, ``refits``, ``written``, ``training_episodes`` and ``online_episodes`` per
  action, ``held_actions``, ``learnt_model_id``, ``learnt_from``, ...); ``model_id`` and
  ``actions`` are those of the model serving now (it changes between episodes as it learns).
- status also carries ``status_queries``: ``{answered, refused}`` (status is answered from a
  snapshot rebuilt at most every ``--status-interval-ms``, at most ``--status-max-hz`` times a
  second; queries beyond get no answer) and ``certificates``: null, or per TLS certificate of
  the session ``{what, subject, not_after, days_left, expired}``.
- status also carries ``counters.pending`` (frames taken in, not yet accounted) and
  ``counters.bad_reasons`` ({reason: count}). ``received == processed + decimated + dropped +
  bad + outside_episode + pending`` holds in every status answer; with no frames in flight
  pending is 0. ``counters.seq_gaps``: Zenoh frames the sender numbered that never reached
  the daemon (holes in ``seq`` between consecutive frames of one episode that passed the
  checks, so a sender may restart its numbering at every start and a rejected frame's seq
  counts for nothing; outside the identity above, since the daemon never received them).

Frames and episodes, as the daemon reads them:

- ``seq`` must strictly increase within an episode (gaps are fine: the daemon numbers
  beliefs by it); a frame whose seq is not above the last accepted one is rejected as bad
  (duplicate or out of order). An episode ``start`` resets this check, so a publisher may
  restart seq at 0 for every sequence. Decimation is counted from the episode's first frame:
  frames with ``(seq - first_seq) % stride == 0`` are processed.
- Episode messages are ordered with the frames by the sender's clock, not by arrival:
  Zenoh does not keep the order between samples of different keys (an ``end`` can overtake
  frames put before it: docs/design.md, *Design reasons*). A ``start``/``end`` with
  ``t_ns`` = T applies before the first frame whose ``t_capture_ns`` >= T. So stamp frames
  and episode messages from one clock (the replay client's ``time.time_ns()``, or clocks
  synchronised to well under a frame period). With no frame waiting, a message applies 50 ms
  after it arrived; frames that reach the daemon 0.5 s or more after the message come
  after it whatever their stamp (clocks that disagree; ``applies_before``,
  ``SENDER_CLOCK_BOUND_S``); frames that arrive with no episode
  open are held 50 ms in case their ``start`` is on its way. An episode that ended by
  ``max_episode_frames`` makes its later ``end`` a rejected one.
- ``start`` while another episode is open ends that one (final decision, reason
  ``superseded``). So does a ``start`` of the open episode's own id stamped later (``t_ns``)
  than the start that opened it: the sender beginning it anew (restarted, or a half-run
  example run again); the stale one ends, ``superseded``, and a new one of that id begins.
  The same start again (a resent message: no ``t_ns``, or one not later) is rejected
  (``duplicate_start``), as are an ``end`` without a ``start`` (``end_without_start``) or
  with another id (``unknown_episode``); all count in ``control_rejected``. ``flexstate
  record`` applies the same rules.
- All-black / edge-less frames are not errors: they are *missing evidence* (belief
  ``missing: true``, the filter advances by the transitions only). Frames are rejected
  (``bad``, by reason in ``bad_reasons``), sizes first, before anything is decoded:
  ``empty`` (no payload), ``size`` (a payload of another size than the daemon's H*W bytes),
  ``attachment_size`` (metadata over ``MAX_ATTACHMENT_BYTES``), ``wire`` (metadata missing,
  undecodable or not matching the payload), ``shape`` (another shape than the daemon's, the
  same bytes), ``seq`` (not above the last one of the episode), ``model_error`` (the model
  failed on the frames).

Late joiners (a subscriber that starts after a decision was published) get the recent
decisions in either of two ways; both are served by the daemon at all times:

1. ``zenoh.ext.declare_advanced_subscriber(session, keys.decision, handler,
   history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=N),
   recovery=zenoh.ext.RecoveryConfig(heartbeat=True))``: the daemon's decision publisher is
   a ``zenoh.ext`` AdvancedPublisher with a cache (the last ``decision_history`` decisions,
   default 64), publisher detection and sample-miss detection (sporadic heartbeat, 0.5 s), so
   the history arrives through the same handler as live decisions, oldest first, and a
   decision lost on a congested link is fetched again. (Decisions and beliefs are published
   with congestion control DROP, decisions at priority INTERACTIVE_HIGH: a subscriber too
   slow to keep up loses samples on the wire rather than stalling the daemon for everyone.)
2. A plain subscriber on ``keys.decision`` plus ``session.get(keys.decision,
   consolidation=zenoh.ConsolidationMode.NONE)``: the daemon's queryable on the decision key
   answers with one reply per recent decision (oldest first). Without ``NONE`` Zenoh's
   default consolidation keeps only the last reply. De-duplicate by ``(episode, kind)``.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

from flexstate.errors import FlexstateError

__all__ = [
    "VERSION",
    "DEFAULT_PREFIX",
    "DEFAULT_CAM",
    "SCHEMA_FRAME",
    "SCHEMA_EPISODE",
    "SCHEMA_BELIEF",
    "SCHEMA_DECISION",
    "SCHEMA_STATUS",
    "SCHEMA_PREVIEW",
    "SCHEMA_OUTCOME",
    "WireError",
    "Keys",
    "pack",
    "unpack",
    "frame_meta",
    "check_frame_meta",
    "MAX_ATTACHMENT_BYTES",
    "episode_msg",
    "check_episode_msg",
    "SENDER_CLOCK_BOUND_S",
    "applies_before",
    "check_label",
    "outcome_msg",
    "check_outcome",
    "MSGPACK_ENCODING",
    "encoding_for",
    "belief_msg",
    "check_belief",
    "decision_msg",
    "check_decision",
    "status_msg",
    "check_status",
    "preview_msg",
    "check_preview",
    "PREVIEW_FORMATS",
    "COUNTERS",
    "FINAL_REASONS",
]

VERSION = 1
DEFAULT_PREFIX = "flexstate"
DEFAULT_CAM = "cam0"

SCHEMA_FRAME = "flexstate.frame.v1"
SCHEMA_EPISODE = "flexstate.episode.v1"
SCHEMA_BELIEF = "flexstate.belief.v1"
SCHEMA_DECISION = "flexstate.decision.v1"
SCHEMA_STATUS = "flexstate.status.v1"
SCHEMA_PREVIEW = "flexstate.preview.v1"
SCHEMA_OUTCOME = "flexstate.outcome.v1"

MAX_FRAME_SIDE = 4096
# A frame's metadata packs to about 60 bytes (frame_meta); 4 KiB leaves room for fields a
# later schema adds and is still nothing to decode. Checked before decoding, by the daemon
# and the recorder alike: a 60 MB msgpack attachment decoded first froze the daemon.
MAX_ATTACHMENT_BYTES = 4096
INT64_LIMIT = 2**63      # msgpack carries integers up to 2**64 - 1; seq and times are int64 here

# The bound on a sender's clock in the ordering of episode messages and frames (below,
# ``applies_before``): a frame that arrived this long after an episode message comes after it
# whatever its stamp. The daemon's pipeline and its seq-gap count use it; ``flexstate record``
# takes it as its default ``--grace``.
SENDER_CLOCK_BOUND_S = 0.5


def applies_before(event_t_ns: int, event_arrival: float, t_capture_ns: int, arrival: float,
                   bound: float) -> bool:
    """Does an episode message stamped ``event_t_ns`` apply before this frame? The one
    ordering rule for both keys (Zenoh does not order samples of different keys): by the
    sender's clock, bounded by arrival. It does when the frame was captured at or after the
    message's stamp (one clock for both), or when the frame arrived ``bound`` or more after
    the message did (clocks that disagree or stepped: one absurd stamp costs at most
    ``bound`` of frames). ``event_arrival``, ``arrival`` and ``bound`` in one unit of the
    receiver's monotonic clock (the daemon: ns; the recorder: s)."""
    return t_capture_ns >= event_t_ns or arrival - event_arrival >= bound


def _is_stamp(x: Any) -> bool:
    """A sequence number or a time in ns: an integer that fits the daemon's int64 arrays."""
    return isinstance(x, int) and not isinstance(x, bool) and 0 <= x < INT64_LIMIT
MSGPACK_ENCODING = "application/msgpack"

COUNTERS = ("received", "decimated", "dropped", "bad", "processed", "published",
            "outside_episode", "episodes", "decisions", "control_rejected")
FINAL_REASONS = ("end", "superseded", "max_length", "stillness", "source_end", "shutdown")


class WireError(FlexstateError, ValueError):
    """A message that does not follow the contract. The text says which field and why.
    Under flexstate's one error root, so a command line shows it as one line."""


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
        self.recorder = f"{base}/recorder"     # liveliness: a ``flexstate record`` is listening
        self.preview = f"{base}/preview"       # a few small frames a second, for the live view
        self.outcome = f"{base}/outcome"       # the told outcome of an episode (on-line learning)

    @staticmethod
    def any_cam(prefix: str, what: str) -> str:
        """A key expression for ``what`` on every camera under ``prefix``."""
        return f"{prefix}/*/{what}"


def pack(msg: dict[str, Any]) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def _string_keys(m: dict[Any, Any]) -> dict[str, Any]:
    """msgpack's hook for every map it decodes, nested ones too: string keys only. A bytes key
    (msgpack allows it, ``strict_map_key`` too) passed the checks and then ended ``sub --json``
    and ``query`` in ``json.dumps``."""
    for k in m:
        if type(k) is not str:
            raise WireError(f"map key {k!r} is not a string")
    return m


def unpack(data: bytes | bytearray | memoryview, schema: str = "message") -> dict[str, Any]:
    """Decode a msgpack map (string keys at every level) and check its version; raise
    WireError otherwise."""
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, object_hook=_string_keys)
    except WireError as exc:
        raise WireError(f"{schema}: {exc}") from None
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError(f"{schema}: undecodable payload ({type(exc).__name__}: {exc})") from None
    if not isinstance(msg, dict):
        raise WireError(f"{schema}: expected a msgpack map, got {type(msg).__name__}")
    if not _is_int(msg.get("v")) or msg["v"] != VERSION:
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
    if not _is_stamp(seq):
        raise WireError(f"frame: seq={seq!r} must be an integer in 0..2**63-1")
    if not _is_stamp(t):
        raise WireError(f"frame: t_capture_ns={t!r} must be an integer in 0..2**63-1 "
                        "(nanoseconds since the Unix epoch)")
    if (not isinstance(shape, list) or len(shape) != 2
            or not all(_is_int(s) and 0 < s <= MAX_FRAME_SIDE for s in shape)):
        raise WireError(f"frame: shape={shape!r} must be [height, width] with sides in 1..{MAX_FRAME_SIDE}")
    if dtype != "uint8":
        raise WireError(f"frame: dtype={dtype!r}, only 8-bit grey ('uint8') frames are accepted")
    if payload_len != shape[0] * shape[1]:
        raise WireError(f"frame: payload of {payload_len} bytes does not match shape {shape} "
                        f"({shape[0] * shape[1]} bytes)")
    return meta


def episode_msg(kind: str, episode: str, t_ns: int, label: str | None = None,
                name: str | None = None) -> bytes:
    """A control message: ``kind`` is ``start`` or ``end``; ``label`` is optional ground truth,
    ``name`` the sequence's name where it came from (a recorder names its video by it)."""
    msg: dict[str, Any] = {"v": VERSION, "kind": kind, "episode": str(episode), "t_ns": int(t_ns)}
    if label is not None:
        msg["label"] = str(label)
    if name is not None:
        msg["name"] = str(name)
    return pack(msg)


def check_label(label: Any) -> str:
    """An episode's ground-truth label: a non-empty string of at most 256 characters."""
    if not isinstance(label, str) or not label or len(label) > 256:
        raise WireError(f"episode: label={label!r} must be a non-empty string of at most 256 characters")
    return label


def check_episode_msg(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    msg = unpack(data, SCHEMA_EPISODE)
    if msg.get("kind") not in ("start", "end"):
        raise WireError(f"episode: kind={msg.get('kind')!r} must be 'start' or 'end'")
    ep = msg.get("episode")
    if not isinstance(ep, str) or not ep or len(ep) > 256:
        raise WireError(f"episode: episode={ep!r} must be a non-empty string of at most 256 characters")
    label = msg.get("label")
    if label is not None:
        check_label(label)
    name = msg.get("name")
    if name is not None and (not isinstance(name, str) or not name or len(name) > 256):
        raise WireError(f"episode: name={name!r} must be a non-empty string of at most 256 characters")
    t = msg.get("t_ns")
    if t is not None and not _is_stamp(t):
        raise WireError(f"episode: t_ns={t!r} must be an integer in 0..2**63-1 (nanoseconds since "
                        "the Unix epoch) or absent")
    return msg


def outcome_msg(episode: str, label: str, t_ns: int | None = None) -> bytes:
    """The told outcome (ground-truth label) of an episode, for the daemon to learn from."""
    msg: dict[str, Any] = {"v": VERSION, "episode": str(episode), "label": str(label)}
    if t_ns is not None:
        msg["t_ns"] = int(t_ns)
    return pack(msg)


def check_outcome(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Validate an outcome message: ``episode`` and ``label`` non-empty strings of at most 256
    characters, ``t_ns`` an integer in 0..2**63-1 or absent."""
    msg = unpack(data, SCHEMA_OUTCOME)
    ep = msg.get("episode")
    if not isinstance(ep, str) or not ep or len(ep) > 256:
        raise WireError(f"outcome: episode={ep!r} must be a non-empty string of at most 256 characters")
    label = msg.get("label")
    if not isinstance(label, str) or not label or len(label) > 256:
        raise WireError(f"outcome: label={label!r} must be a non-empty string of at most 256 characters")
    t = msg.get("t_ns")
    if t is not None and not _is_stamp(t):
        raise WireError(f"outcome: t_ns={t!r} must be an integer in 0..2**63-1 or absent")
    return msg


def encoding_for(schema: str) -> str:
    """The Zenoh encoding string of a message: ``application/msgpack;<schema>``
    (``zenoh.Encoding(encoding_for(SCHEMA_BELIEF))``)."""
    return f"{MSGPACK_ENCODING};{schema}"


def _floats(values: Any) -> list[float]:
    return [float(x) for x in values]


def belief_msg(*, cam: str, episode: str, frame: int, seq: int, t_capture_ns: int, t_publish_ns: int,
               missing: bool, map_state: int, state_posterior: Any, actions: Any, log_likelihood: Any,
               posterior: Any, decision: dict[str, Any] | None = None, t_receive_ns: int | None = None,
               n_processed: int | None = None, novel: bool | None = None,
               model_id: str | None = None, unknown_reason: str | None = None) -> dict[str, Any]:
    """The belief after one processed frame (a dict; ``pack`` it to send). ``novel``: the
    episode so far is unlike every training episode (flex method); ``model_id``: the model
    that made it; ``unknown_reason``: why this episode gets no early decision
    (``"novel_scene"``: its first frames show a scene unlike every known one)."""
    msg: dict[str, Any] = {
        "v": VERSION, "cam": cam, "episode": episode, "frame": int(frame), "seq": int(seq),
        "t_capture_ns": int(t_capture_ns), "t_publish_ns": int(t_publish_ns), "missing": bool(missing),
        "map_state": int(map_state), "state_posterior": _floats(state_posterior),
        "actions": [str(a) for a in actions], "log_likelihood": _floats(log_likelihood),
        "posterior": _floats(posterior), "decision": decision,
    }
    if t_receive_ns is not None:
        msg["t_receive_ns"] = int(t_receive_ns)
    if n_processed is not None:
        msg["n_processed"] = int(n_processed)
    if novel is not None:
        msg["novel"] = bool(novel)
    if model_id is not None:
        msg["model_id"] = str(model_id)
    if unknown_reason is not None:
        msg["unknown_reason"] = str(unknown_reason)
    return msg


def _need(msg: dict[str, Any], schema: str, **types: Any) -> None:
    for name, typ in types.items():
        value = msg.get(name)
        if not isinstance(value, typ) or (isinstance(value, bool) and typ is not bool):
            raise WireError(f"{schema}: {name}={value!r} has the wrong type")


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_finite(x: Any) -> bool:
    """A number a view can draw and JSON can carry: NaN and +-inf are no probability, time or
    latency (one NaN in a decision ended every page of the live view, json allow_nan=False)."""
    return _is_number(x) and math.isfinite(x)


def _is_probability(x: Any) -> bool:
    return _is_finite(x) and 0.0 <= x <= 1.0 + 1e-9


def _probabilities(values: Any, what: str) -> None:
    """Numbers in [0, 1]: what the views draw as bars. One comparison chain per value (this
    runs for every belief a client decodes): NaN fails it, a non-number raises TypeError, a
    boolean (which compares as 0 or 1) is refused by identity."""
    try:
        if all(p is not True and p is not False and 0.0 <= p <= 1.0 + 1e-9 for p in values):
            return
    except TypeError:
        pass
    raise WireError(f"{what} must hold probabilities in [0, 1], got {values!r}")


def _stamps(msg: dict[str, Any], schema: str, *names: str) -> None:
    """Times (ns since the epoch) the views subtract and draw: int64, never negative."""
    for name in names:
        value = msg.get(name)
        if value is not None and not _is_stamp(value):
            raise WireError(f"{schema}: {name}={value!r} must be an integer in 0..2**63-1 (nanoseconds)")


def _optional(msg: dict[str, Any], schema: str, **tests: Any) -> None:
    for name, test in tests.items():
        value = msg.get(name)
        if value is not None and not test(value):
            raise WireError(f"{schema}: {name}={value!r} has the wrong type")


def check_belief(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    msg = unpack(data, SCHEMA_BELIEF)
    _need(msg, "belief", cam=str, episode=str, frame=int, seq=int, t_capture_ns=int, t_publish_ns=int,
          missing=bool, map_state=int, state_posterior=list, actions=list, log_likelihood=list,
          posterior=list)
    _stamps(msg, "belief", "t_capture_ns", "t_publish_ns", "t_receive_ns")
    a = len(msg["actions"])
    if len(msg["posterior"]) != a or len(msg["log_likelihood"]) != a:
        raise WireError(f"belief: {a} actions but {len(msg['posterior'])} posteriors and "
                        f"{len(msg['log_likelihood'])} log-likelihoods")
    if not all(isinstance(x, str) for x in msg["actions"]):
        raise WireError(f"belief: actions={msg['actions']!r} must be strings")
    _probabilities(msg["posterior"], "belief: posterior")
    _probabilities(msg["state_posterior"], "belief: state_posterior")
    # A log-likelihood may be -inf (a path the model rules out), never NaN or +inf.
    if not all(_is_number(x) and x == x and x != math.inf for x in msg["log_likelihood"]):
        raise WireError(f"belief: log_likelihood={msg['log_likelihood']!r} must be numbers (-inf allowed, "
                        "not NaN or +inf)")
    decision = msg["decision"]
    if decision is not None:
        if not isinstance(decision, dict):
            raise WireError(f"belief: decision={decision!r} must be null or a map")
        _optional(decision, "belief: decision", action=lambda x: isinstance(x, str),
                  probability=_is_probability, frame=_is_int)
    _optional(msg, "belief", novel=lambda x: isinstance(x, bool), model_id=lambda x: isinstance(x, str),
              unknown_reason=lambda x: isinstance(x, str))
    return msg


def decision_msg(*, cam: str, episode: str, kind: str, action: str | None, probability: float | None,
                 posterior: dict[str, float], frame: int | None, first_frame: int | None, n_processed: int,
                 t_capture_ns: int | None, t_publish_ns: int, reason: str,
                 label: str | None = None, model_id: str | None = None,
                 unknown_reason: str | None = None) -> dict[str, Any]:
    """An early or final decision. ``latency_ms`` is computed here (publish - capture).
    ``unknown_reason``: why the episode got no early decision (``"novel_scene"``)."""
    if kind not in ("early", "final"):
        raise WireError(f"decision: kind={kind!r} must be 'early' or 'final'")
    latency = None if t_capture_ns is None else (int(t_publish_ns) - int(t_capture_ns)) / 1e6
    msg: dict[str, Any] = {
        "v": VERSION, "cam": cam, "episode": episode, "kind": kind, "action": action,
        "probability": None if probability is None else float(probability),
        "posterior": {str(k): float(p) for k, p in posterior.items()},
        "frame": None if frame is None else int(frame),
        "first_frame": None if first_frame is None else int(first_frame),
        "n_processed": int(n_processed),
        "t_capture_ns": None if t_capture_ns is None else int(t_capture_ns),
        "t_publish_ns": int(t_publish_ns), "latency_ms": latency, "reason": reason,
    }
    if label is not None:
        msg["label"] = str(label)
    if model_id is not None:
        msg["model_id"] = str(model_id)
    if unknown_reason is not None:
        msg["unknown_reason"] = str(unknown_reason)
    return msg


def check_decision(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    msg = unpack(data, SCHEMA_DECISION)
    _need(msg, "decision", cam=str, episode=str, kind=str, posterior=dict, n_processed=int,
          t_publish_ns=int)
    if msg["kind"] not in ("early", "final"):
        raise WireError(f"decision: kind={msg['kind']!r} must be 'early' or 'final'")
    _stamps(msg, "decision", "t_publish_ns", "t_capture_ns")
    if msg.get("action") is not None and not isinstance(msg["action"], str):
        raise WireError(f"decision: action={msg['action']!r} must be a string or null")
    posterior = msg["posterior"]
    if not all(isinstance(k, str) for k in posterior):
        raise WireError(f"decision: posterior={posterior!r} must map action names to probabilities")
    _probabilities(list(posterior.values()), "decision: posterior")
    _optional(msg, "decision", probability=_is_probability, latency_ms=_is_finite, frame=_is_int,
              first_frame=_is_int, t_capture_ns=_is_int, label=lambda x: isinstance(x, str),
              model_id=lambda x: isinstance(x, str), unknown_reason=lambda x: isinstance(x, str))
    return msg


def status_msg(*, cam: str, uptime_s: float, model_id: str, actions: Any, config: dict[str, Any],
               source: dict[str, Any], episode: dict[str, Any] | None, counters: dict[str, Any],
               **extra: Any) -> dict[str, Any]:
    missing = [c for c in COUNTERS if c not in counters]
    if missing:
        raise WireError(f"status: counters lack {missing}")
    return {"v": VERSION, "cam": cam, "uptime_s": float(uptime_s), "model_id": model_id,
            "actions": [str(a) for a in actions], "config": config, "source": source,
            "episode": episode, "counters": counters, **extra}


def check_status(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    msg = unpack(data, SCHEMA_STATUS)
    _need(msg, "status", cam=str, uptime_s=(int, float), model_id=str, actions=list, config=dict,
          counters=dict)
    if not _is_finite(msg["uptime_s"]) or msg["uptime_s"] < 0:
        raise WireError(f"status: uptime_s={msg['uptime_s']!r} must be a finite number >= 0")
    missing = [c for c in COUNTERS if not _is_int(msg["counters"].get(c))]
    if missing:
        raise WireError(f"status: counters {missing} missing or not integers")
    return msg


# -- preview (``<prefix>/<cam>/preview``): what the live view draws of the frames -----------
PREVIEW_FORMATS = ("jpeg", "png")
MAX_PREVIEW_BYTES = 256 * 1024   # a 128x128 grey JPEG is ~3-6 KB; far more is no preview
MAX_PREVIEW_POINTS = 4096
MAX_MASK_SIDE = 64
MAX_MASK_LAYERS = 4


def preview_msg(*, cam: str, seq: int, t_capture_ns: int, t_publish_ns: int, image: bytes, fmt: str,
                size: tuple[int, int], frame_shape: tuple[int, int], points: Any,
                roi: Any = None, mask: dict[str, Any] | None = None) -> dict[str, Any]:
    """A downscaled frame and its key points. ``size`` = the image's (height, width);
    ``points`` = key points ``[[x, y], ...]`` in the *frame's* pixel coordinates (of
    ``frame_shape``), empty when the frame has too few edges (missing evidence); ``roi`` =
    ``[x0, y0, x1, y1]`` around them in frame coordinates, or None; ``mask`` = the method's
    overlay, ``{size, layers, bits}`` (``flexstate_service.preview.pack_mask``), or None."""
    msg = {"v": VERSION, "cam": cam, "seq": int(seq), "t_capture_ns": int(t_capture_ns),
            "t_publish_ns": int(t_publish_ns), "format": fmt, "image": bytes(image),
            "size": [int(size[0]), int(size[1])], "frame_shape": [int(frame_shape[0]), int(frame_shape[1])],
            "points": [[int(x), int(y)] for x, y in points],
            "roi": None if roi is None else [int(v) for v in roi]}
    if mask is not None:
        msg["mask"] = {"size": [int(mask["size"][0]), int(mask["size"][1])],
                       "layers": [str(n) for n in mask["layers"]], "bits": bytes(mask["bits"])}
    return msg


def _check_mask(mask: Any) -> None:
    if not isinstance(mask, dict):
        raise WireError(f"preview: mask={mask!r} must be null or a map")
    size, layers, bits = mask.get("size"), mask.get("layers"), mask.get("bits")
    if (not isinstance(size, list) or len(size) != 2
            or not all(_is_int(s) and 0 < s <= MAX_MASK_SIDE for s in size)):
        raise WireError(f"preview: mask size={size!r} must be [h, w] with sides in 1..{MAX_MASK_SIDE}")
    if (not isinstance(layers, list) or not 0 < len(layers) <= MAX_MASK_LAYERS
            or not all(isinstance(n, str) and 0 < len(n) <= 32 for n in layers)):
        raise WireError(f"preview: mask layers={layers!r} must be 1..{MAX_MASK_LAYERS} names of 1-32 characters")
    need = (len(layers) * size[0] * size[1] + 7) // 8
    if not isinstance(bits, bytes) or len(bits) != need:
        raise WireError(f"preview: mask bits must be {need} bytes for {len(layers)} layers of {size}, got "
                        f"{len(bits) if isinstance(bits, bytes) else type(bits).__name__}")


def check_preview(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    msg = unpack(data, SCHEMA_PREVIEW)
    _need(msg, "preview", cam=str, seq=int, t_capture_ns=int, t_publish_ns=int, format=str,
          image=bytes, size=list, frame_shape=list, points=list)
    _stamps(msg, "preview", "t_capture_ns", "t_publish_ns")
    if msg["format"] not in PREVIEW_FORMATS:
        raise WireError(f"preview: format={msg['format']!r} must be one of {PREVIEW_FORMATS}")
    if not msg["image"] or len(msg["image"]) > MAX_PREVIEW_BYTES:
        raise WireError(f"preview: image of {len(msg['image'])} bytes, need 1..{MAX_PREVIEW_BYTES}")
    for name in ("size", "frame_shape"):
        v = msg[name]
        if len(v) != 2 or not all(_is_int(s) and 0 < s <= MAX_FRAME_SIDE for s in v):
            raise WireError(f"preview: {name}={v!r} must be [height, width] with sides in 1..{MAX_FRAME_SIDE}")
    pts = msg["points"]
    if len(pts) > MAX_PREVIEW_POINTS or not all(
            isinstance(p, list) and len(p) == 2 and _is_int(p[0]) and _is_int(p[1]) for p in pts):
        raise WireError(f"preview: points must be at most {MAX_PREVIEW_POINTS} [x, y] integer pairs")
    roi = msg.get("roi")
    if roi is not None and (not isinstance(roi, list) or len(roi) != 4 or not all(_is_int(v) for v in roi)):
        raise WireError(f"preview: roi={roi!r} must be null or [x0, y0, x1, y1] integers")
    if msg.get("mask") is not None:
        _check_mask(msg["mask"])
    return msg
