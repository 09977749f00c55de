"""The daemon's configuration: one frozen dataclass, loaded from a TOML file, then CLI flags.

TOML layout (every key optional; names as the fields below)::

    model = "models/dynamic.flexmodel"
    source = "zenoh"            # or "camera:0", "camera:rtsp://...", "file:clip.avi"
    cam = "cam0"               # or several served by one process: ["cam0", "cam1"] or "cam0,cam1"
    stride = 3
    episodes = "control"        # "control" | "source" | "motion"

    [zenoh]                     # defaults for the standard Zenoh flags
    mode = "peer"
    listen = ["tcp/127.0.0.1:7447"]

Unknown keys are errors (a typo must not silently fall back to a default). Every value is
checked, type first, when the config is made: a bad one is one ConfigError naming the key and
the value, before anything starts. Relative paths in the file are relative to its folder.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flexstate.errors import ConfigError
from flexstate_clients.wire import DEFAULT_CAM, DEFAULT_PREFIX, Keys, WireError

__all__ = ["ServiceConfig", "SourceSpec", "parse_source", "parse_pace", "parse_shape", "load_config"]

EPISODE_MODES = ("auto", "control", "source", "motion")
LOG_FORMATS = ("kv", "json")
LOG_LEVELS = ("debug", "info", "warning", "error")
ZENOH_KEYS = ("config", "connect", "listen", "mode")


@dataclass(frozen=True)
class SourceSpec:
    """A parsed ``--source``: kind is "zenoh", "camera" or "file"; target the index/URL/path."""

    kind: str
    target: str | int | None = None

    def __str__(self) -> str:
        return self.kind if self.target is None else f"{self.kind}:{self.target}"


def parse_source(text: str) -> SourceSpec:
    if text == "zenoh":
        return SourceSpec("zenoh")
    kind, sep, target = text.partition(":")
    if not sep or not target or kind not in ("camera", "file"):
        raise ConfigError(f"source={text!r}: use 'zenoh', 'camera:INDEX_OR_URL' or 'file:PATH'")
    if kind == "camera":
        return SourceSpec("camera", int(target) if target.isdigit() else target)
    return SourceSpec("file", target)


def parse_pace(value: str | float | int) -> str | float:
    """"native" (the file's frame rate), "max" (as fast as the pipeline takes frames) or a
    positive multiple of the native rate (2 = twice as fast)."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("native", "max"):
            return v
        try:
            value = float(v.rstrip("x"))
        except ValueError:
            raise ConfigError(f"pace={value!r}: use 'native', 'max' or a multiple such as 2 or '0.5x'") from None
    if isinstance(value, bool) or not float(value) > 0:
        raise ConfigError(f"pace={value!r}: a multiple of the native rate must be > 0")
    return float(value)


def parse_shape(value: str | list[int] | tuple[int, ...] | None) -> tuple[int, int] | None:
    if value is None:
        return None
    if isinstance(value, str):
        parts = value.lower().replace(",", "x").split("x")
        try:
            value = [int(p) for p in parts]
        except ValueError:
            raise ConfigError(f"frame_shape={value!r}: use HEIGHTxWIDTH, e.g. 256x256") from None
    if len(value) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 4096
                                  for v in value):
        raise ConfigError(f"frame_shape={value!r}: need [height, width] with sides in 1..4096")
    return (int(value[0]), int(value[1]))


MAX_CAMS = 64               # cameras in one process: each has its ring (ring_capacity frames)
MAX_RING_CAPACITY = 65_536   # 4 GiB of 256x256 frames: more is a typo, not a plan


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _is_str(x: Any) -> bool:
    return isinstance(x, str) and x != ""


def _optional(test: Callable[[Any], bool]) -> Callable[[Any], bool]:
    return lambda x: x is None or test(x)


@dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    """Everything ``flexstate serve`` needs besides the model file's own contents."""

    model: str | None = None            # None: the shipped default (flexstate.io.zoo)
    source: str = "zenoh"
    cam: str = DEFAULT_CAM              # one camera id, or several: "cam0,cam1" (a TOML list becomes this)
    prefix: str = DEFAULT_PREFIX
    stride: int | None = None           # None: the model's training stride
    batch: int = 8                      # B: most frames per feature-extraction call (see README)
    ring_capacity: int = 512            # frame slots (0.5 s at 1 kHz)
    busy_poll: bool = False             # wait for frames spinning, not sleeping: a core for latency
    thread_per_camera: bool = False     # several cameras: a pipeline thread each (the old way, to measure against)
    frame_shape: tuple[int, int] | None = None  # None: the model's meta["frame_shape"], else 256x256
    pace: str | float = "native"        # file source: "native", "max" or a multiple
    fps: float | None = None            # file source: rate of a frame folder (no rate of its own)
    loop: int = 1                       # file source: passes over the file; 0 = forever
    exit_when_done: bool = False        # file source: exit 0 after the last pass is scored
    episodes: str = "auto"              # auto = control for zenoh, source for file/camera
    motion_threshold: float = 6.0       # motion mode: mean |frame - previous| that starts an episode
    still_threshold: float = 1.5        # motion mode: below this a frame counts as still
    still_frames: int = 20              # motion mode: this many still frames in a row end it
    max_episode_frames: int = 0         # any mode: end an episode after this many source frames; 0 = off
    decision_history: int = 64          # recent decisions kept for late joiners
    preview_hz: float = 15.0            # <prefix>/<cam>/preview images a second for the live view; 0 = off
    status_interval_ms: float = 25.0    # a status answer is rebuilt at most this often (a snapshot between)
    status_max_hz: float = 100.0        # status answers a second per camera, at most; more go unanswered
    retry_initial_s: float = 0.5        # source back-off: first wait ...
    retry_max_s: float = 10.0           # ... doubling up to this
    seed: int | None = None             # key-point sampling seed per episode; None: the model's
    learn: bool = False                 # fold told outcomes (<prefix>/<cam>/outcome) into the live model
    learn_to: str | None = None         # ... and write every new version to this file (implies learn)
    refit_every: int = 10               # refit the whole model after this many learnt episodes; 0 = never
    learn_actions: tuple[str, ...] | None = None  # the labels an outcome may carry; None: the model's actions
    learn_keep: int = 256               # told episodes kept per action to learn from (the newest; trained ones always)
    learn_hold: int = 256               # ended episodes held for an outcome still to come ...
    learn_keep_mb: float = 64.0         # ... and at most this many MB of them
    learn_waiting: int = 4096           # outcomes waiting for their episode (open or not yet seen), at most
    learn_write_every: int = 16         # --learn-to written after this many learnt outcomes ...
    learn_write_s: float = 10.0         # ... or this many seconds after the first unwritten one (and at stop)
    learn_versions: int = 5             # numbered versions kept beside --learn-to (FILE.versions/vN.flexmodel)
    learn_gate_tolerance: float = 0.05  # a refit is served if its accuracy is at least the serving model's minus this
    outcome_wait_s: float = 30.0        # an outcome for an open episode waits this long for its end
    log_level: str = "info"
    log_format: str = "kv"
    zenoh_mode: str | None = None
    zenoh_connect: tuple[str, ...] | None = None
    zenoh_listen: tuple[str, ...] | None = None
    zenoh_config: str | None = None

    def __post_init__(self) -> None:
        def check(cond: bool, name: str, what: str) -> None:
            if not cond:
                raise ConfigError(f"{name}={getattr(self, name)!r}: {what}")

        # Types first, every field: a value of the wrong type (seed = "x", --seed -1 further
        # down) passed here before and failed in the middle of serving.
        for name, test, what in _FIELD_TYPES:
            check(test(getattr(self, name)), name, what)
        spec = parse_source(self.source)  # a bad --source fails here, not when the daemon starts
        cams = self.cam if isinstance(self.cam, str) else ",".join(self.cam)
        object.__setattr__(self, "cam", cams)
        names = cams.split(",")
        try:
            for name in names:
                Keys(self.prefix, name)
        except WireError as exc:
            raise ConfigError(str(exc) if len(names) == 1 else f"cam={cams!r}: {exc}") from None
        check(len(set(names)) == len(names), "cam", "names a camera twice")
        check(len(names) <= MAX_CAMS, "cam", f"at most {MAX_CAMS} cameras in one process")
        if len(names) > 1:
            # One file or OpenCV camera is one camera; several come over Zenoh.
            check(spec.kind == "zenoh", "cam", f"several cameras need source 'zenoh' (source={self.source!r} "
                  "is one camera): run one daemon per file or OpenCV camera")
            # One model in memory, learnt from one camera's outcomes: not designed yet.
            check(not (self.learn or self.learn_to is not None), "cam",
                  "on-line learning (learn, learn_to) serves one camera: run one daemon per camera to learn")
        check(self.stride is None or (isinstance(self.stride, int) and self.stride >= 1), "stride", "must be >= 1")
        check(1 <= self.batch <= 4096, "batch", "must be in 1..4096")
        check(1 <= self.ring_capacity <= MAX_RING_CAPACITY, "ring_capacity", f"must be in 1..{MAX_RING_CAPACITY}")
        check(self.seed is None or 0 <= self.seed < 2**63, "seed", "must be an integer in 0..2**63-1")
        check(self.refit_every >= 0, "refit_every", "must be >= 0 (0 = never)")
        check(1 <= self.learn_keep <= 100_000, "learn_keep", "must be in 1..100000")
        check(1 <= self.learn_hold <= 100_000, "learn_hold", "must be in 1..100000")
        check(1 <= self.learn_waiting <= 1_000_000, "learn_waiting", "must be in 1..1000000")
        check(1 <= self.learn_write_every <= 1_000_000, "learn_write_every", "must be in 1..1000000")
        check(0 < self.learn_write_s <= 86_400, "learn_write_s", "must be in (0, 86400]")
        check(1 <= self.learn_versions <= 1000, "learn_versions", "must be in 1..1000")
        check(0 <= self.learn_gate_tolerance <= 1, "learn_gate_tolerance", "must be in [0, 1]")
        check(0 < self.learn_keep_mb <= 65_536, "learn_keep_mb", "must be in (0, 65536]")
        check(self.outcome_wait_s > 0, "outcome_wait_s", "must be > 0")
        if self.learn_actions is not None:
            v = self.learn_actions
            if isinstance(v, str):
                v = tuple(a.strip() for a in v.split(",") if a.strip())
            if (not isinstance(v, list | tuple) or not v
                    or not all(isinstance(a, str) and 0 < len(a) <= 256 for a in v)):
                raise ConfigError(f"learn_actions={self.learn_actions!r}: must be a non-empty list of labels "
                                  "(1-256 characters each)")
            object.__setattr__(self, "learn_actions", tuple(v))
        if self.learn_to is not None:
            object.__setattr__(self, "learn", True)
        for flag in ("busy_poll", "exit_when_done", "learn"):
            check(isinstance(getattr(self, flag), bool), flag, "must be true or false")
        object.__setattr__(self, "frame_shape", parse_shape(self.frame_shape))
        object.__setattr__(self, "pace", parse_pace(self.pace))
        check(self.fps is None or self.fps > 0, "fps", "must be > 0")
        check(self.loop >= 0, "loop", "must be >= 0 (0 = forever)")
        check(self.episodes in EPISODE_MODES, "episodes", f"choose one of {EPISODE_MODES}")
        check(self.motion_threshold > self.still_threshold >= 0, "motion_threshold",
              f"must exceed still_threshold={self.still_threshold} >= 0")
        check(self.still_frames >= 1, "still_frames", "must be >= 1")
        check(self.max_episode_frames >= 0, "max_episode_frames", "must be >= 0 (0 = off)")
        check(1 <= self.decision_history <= 10_000, "decision_history", "must be in 1..10000")
        check(0 <= self.preview_hz <= 1000, "preview_hz", "must be in 0..1000 (0 = off)")
        check(0 <= self.status_interval_ms <= 60_000, "status_interval_ms", "must be in 0..60000")
        check(1 <= self.status_max_hz <= 100_000, "status_max_hz", "must be in 1..100000")
        check(0 < self.retry_initial_s <= self.retry_max_s, "retry_initial_s", "must be in (0, retry_max_s]")
        check(self.log_level in LOG_LEVELS, "log_level", f"choose one of {LOG_LEVELS}")
        check(self.log_format in LOG_FORMATS, "log_format", f"choose one of {LOG_FORMATS}")
        check(self.zenoh_mode in (None, "peer", "client", "router"), "zenoh_mode", "peer, client or router")
        for name in ("zenoh_connect", "zenoh_listen"):
            v = getattr(self, name)
            if v is not None:
                if isinstance(v, str) or not all(isinstance(e, str) for e in v):
                    raise ConfigError(f"{name}={v!r}: must be a list of endpoint strings")
                object.__setattr__(self, name, tuple(v))

    @property
    def cams(self) -> tuple[str, ...]:
        """The camera ids this process serves (``cam`` split at its commas)."""
        return tuple(self.cam.split(","))

    @property
    def source_spec(self) -> SourceSpec:
        return parse_source(self.source)

    @property
    def episode_mode(self) -> str:
        """The resolved episode mode ("auto" becomes control for Zenoh frames, else source)."""
        if self.episodes != "auto":
            return self.episodes
        return "control" if self.source_spec.kind == "zenoh" else "source"

    def replace(self, **changes: Any) -> ServiceConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_mapping(cls, data: dict[str, Any], where: str = "config") -> ServiceConfig:
        data = dict(data)
        zen = data.pop("zenoh", None) or {}
        if not isinstance(zen, dict):
            raise ConfigError(f"{where}: [zenoh] must be a table")
        fields = {f.name for f in dataclasses.fields(cls)} - {f"zenoh_{k}" for k in ZENOH_KEYS}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: "
                              f"{', '.join(sorted(fields))} and the [zenoh] table")
        unknown = sorted(f"zenoh.{k}" for k in set(zen) - set(ZENOH_KEYS))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known in [zenoh]: "
                              f"{', '.join(ZENOH_KEYS)}")
        for k, v in zen.items():
            data[f"zenoh_{k}"] = v
        try:
            return cls(**data)
        except TypeError as exc:
            raise ConfigError(f"{where}: {exc}") from None


_INT, _NUM, _STR = "must be an integer", "must be a finite number", "must be a non-empty string"
_FIELD_TYPES: tuple[tuple[str, Callable[[Any], bool], str], ...] = (
    ("model", _optional(_is_str), _STR),
    ("source", _is_str, _STR),
    ("cam", lambda x: _is_str(x) or (isinstance(x, list | tuple) and len(x) > 0 and all(map(_is_str, x))),
     "must be a camera id, ids separated by commas, or a non-empty list of ids"),
    ("prefix", _is_str, _STR),
    ("stride", _optional(_is_int), _INT),
    ("batch", _is_int, _INT),
    ("ring_capacity", _is_int, _INT),
    ("busy_poll", lambda x: isinstance(x, bool), "must be true or false"),
    ("thread_per_camera", lambda x: isinstance(x, bool), "must be true or false"),
    ("frame_shape", lambda x: x is None or isinstance(x, str | list | tuple), "must be HEIGHTxWIDTH or [height, width]"),
    ("pace", lambda x: isinstance(x, str) or _is_number(x), "must be 'native', 'max' or a number"),
    ("fps", _optional(_is_number), _NUM),
    ("loop", _is_int, _INT),
    ("exit_when_done", lambda x: isinstance(x, bool), "must be true or false"),
    ("episodes", lambda x: isinstance(x, str), "must be a string"),
    ("motion_threshold", _is_number, _NUM),
    ("still_threshold", _is_number, _NUM),
    ("still_frames", _is_int, _INT),
    ("max_episode_frames", _is_int, _INT),
    ("decision_history", _is_int, _INT),
    ("preview_hz", _is_number, _NUM),
    ("status_interval_ms", _is_number, _NUM),
    ("status_max_hz", _is_number, _NUM),
    ("retry_initial_s", _is_number, _NUM),
    ("retry_max_s", _is_number, _NUM),
    ("seed", _optional(_is_int), "must be an integer in 0..2**63-1"),
    ("learn", lambda x: isinstance(x, bool), "must be true or false"),
    ("learn_to", _optional(_is_str), _STR),
    ("refit_every", _is_int, _INT),
    ("learn_actions", lambda x: x is None or isinstance(x, str | list | tuple), "must be a list of labels"),
    ("learn_keep", _is_int, _INT),
    ("learn_hold", _is_int, _INT),
    ("learn_waiting", _is_int, _INT),
    ("learn_write_every", _is_int, _INT),
    ("learn_write_s", _is_number, _NUM),
    ("learn_versions", _is_int, _INT),
    ("learn_gate_tolerance", _is_number, _NUM),
    ("learn_keep_mb", _is_number, _NUM),
    ("outcome_wait_s", _is_number, _NUM),
    ("log_level", lambda x: isinstance(x, str), "must be a string"),
    ("log_format", lambda x: isinstance(x, str), "must be a string"),
    ("zenoh_mode", _optional(lambda x: isinstance(x, str)), "must be a string"),
    ("zenoh_config", _optional(_is_str), _STR),
)
assert {f for f, _, _ in _FIELD_TYPES} | {"zenoh_connect", "zenoh_listen"} == {
    f.name for f in dataclasses.fields(ServiceConfig)}, "every field has a type check"


def _beside(data: dict[str, Any], folder: Path) -> None:
    """Relative paths written in a config file (model, a file: source, [zenoh] config) are
    paths beside that file, wherever the daemon is started from; flags stay relative to the
    working directory."""

    def resolve(path: str) -> str:
        q = Path(path).expanduser()
        return str(q if q.is_absolute() else folder / q)

    for key in ("model", "learn_to"):
        if isinstance(data.get(key), str) and data[key]:
            data[key] = resolve(data[key])
    src = data.get("source")
    if isinstance(src, str) and src.startswith("file:") and len(src) > len("file:"):
        data["source"] = "file:" + resolve(src[len("file:"):])
    zen = data.get("zenoh")
    if isinstance(zen, dict) and isinstance(zen.get("config"), str) and zen["config"]:
        zen["config"] = resolve(zen["config"])


def load_config(path: str | Path | None = None, **overrides: Any) -> ServiceConfig:
    """The TOML file (if any), then ``overrides`` (CLI flags; None values are ignored)."""
    data: dict[str, Any] = {}
    where = "config"
    if path is not None:
        p = Path(path)
        where = str(p)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{p}: no such config file") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: not valid TOML ({exc})") from None
        if "serve" in data and isinstance(data["serve"], dict):
            data = {**data.pop("serve"), **data}  # a [serve] table is accepted too
        _beside(data, p.parent)
    data.update({k: v for k, v in overrides.items() if v is not None})
    return ServiceConfig.from_mapping(data, where)
