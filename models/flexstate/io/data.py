"""Datasets on disk: ``DATA/<action>/<sequence>.{avi,mp4,mkv}`` or ``DATA/<action>/<sequence>/``
holding image files (png, jpg), colour or grey, any resolution. Frames come back grey uint8.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from flexstate.errors import DatasetError

__all__ = ["VIDEO_EXTS", "IMAGE_EXTS", "SequenceRef", "Dataset", "find_dataset", "iter_frames",
           "read_frames", "source_fps", "is_sequence", "MAX_VIDEO_FPS", "MIN_VIDEO_FPS", "VideoWriter", "check_video",
           "write_video", "BadSequence", "SHORT_FRACTION", "frame_size_problem", "typical_frames",
           "too_short"]

VIDEO_EXTS = (".avi", ".mp4", ".mkv")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_FOURCC = "FFV1"   # lossless: what is written is what read_frames returns
# A sequence shorter than this fraction of the usual length of the episodes a model learns
# from (train: the median of the data set; classify: the model's training episodes) is
# "short": its end is a time the read-outs were never fitted on, a coin toss printed as an answer.
SHORT_FRACTION = 0.5


class BadSequence(DatasetError):
    """A video or frame folder that cannot be used whole. ``reason``: ``unreadable`` (no
    frame can be read), ``damaged`` (decoding stops before the end the file declares, or its
    frames change size), ``too_short`` or ``frame_size``; ``detail`` says what was found."""

    def __init__(self, path: str | os.PathLike, reason: str, detail: str) -> None:
        self.path, self.reason, self.detail = Path(path), reason, detail
        super().__init__(f"{path}: {detail}")


def frame_size_problem(shape: tuple[int, ...], expected: tuple[int, ...] | None, what: str = "the model's") -> str | None:
    """The one frame-size rule of train, classify and serve: frames are used at exactly the
    size the model was trained on, never resized. None when ``shape`` (H, W) fits."""
    if expected is None or tuple(shape[:2]) == tuple(expected[:2]):
        return None
    return (f"frames are {shape[1]}x{shape[0]} (width x height) where {what} are {expected[1]}x{expected[0]}; "
            "frames are not resized: resize the video, or train a model on frames of this size")


def typical_frames(meta: dict, stride: int) -> float | None:
    """The mean length of a model's training episodes in source frames (None if unknown)."""
    n, k = meta.get("n_frames"), meta.get("n_sequences")
    if not n or not k:
        return None
    return float(n) / float(k) * max(int(stride), 1)


def too_short(n_source_frames: int, usual: float | None) -> str | None:
    """Why a sequence of ``n_source_frames`` is too short beside episodes ``usual`` frames
    long (the rule above), or None."""
    if usual is None or n_source_frames >= SHORT_FRACTION * usual:
        return None
    return (f"{n_source_frames} frames, under {SHORT_FRACTION:.0%} of the usual {usual:.0f} "
            "(the episodes learnt from)")


@dataclass(frozen=True)
class SequenceRef:
    path: Path
    action: str
    name: str
    scene: str | None = None    # the lab setup it was filmed in, where the data says so


@dataclass(frozen=True)
class Dataset:
    root: Path
    actions: tuple[str, ...]
    sequences: list[SequenceRef]
    manifest: dict | None = None
    left_out: tuple = ()            # BadSequence of each sequence a loader left out

    def keeping(self, kept: list[SequenceRef], left_out: list) -> Dataset:
        """This dataset with only the ``kept`` sequences (the same actions), the rest named."""
        return Dataset(self.root, self.actions, list(kept), self.manifest, tuple(left_out))

    def labels(self) -> list[str]:
        return [s.action for s in self.sequences]

    def scenes(self) -> list[str] | None:
        """Each sequence's scene (``DATA/<scene>/<action>/...`` or a manifest's ``scene``
        field), or None when the data does not name one for every sequence."""
        out = [s.scene for s in self.sequences]
        return None if any(x is None for x in out) else [str(x) for x in out]

    def counts(self) -> dict[str, int]:
        return {a: sum(s.action == a for s in self.sequences) for a in self.actions}


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)


def _holds_sequences(folder: Path) -> bool:
    """Videos, frame folders or action folders inside: a dataset or a folder of sequences,
    whatever images lie beside them (``simulate --preview`` writes a preview.png there)."""
    exts = VIDEO_EXTS + IMAGE_EXTS
    for q in folder.iterdir():
        if q.name.startswith("."):
            continue
        if q.is_file() and q.suffix.lower() in VIDEO_EXTS:
            return True
        if q.is_dir() and any(r.suffix.lower() in exts or r.is_dir() for r in q.iterdir()):
            return True
    return False


def is_sequence(path: Path) -> bool:
    """The one rule of train, evaluate, classify and replay: a video file, or a folder of
    images that holds no sequences of its own (then it is a dataset or a folder of videos)."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() in VIDEO_EXTS
    return path.is_dir() and bool(_image_files(path)) and not _holds_sequences(path)


def find_dataset(root: str | os.PathLike, *, min_actions: int = 2) -> Dataset:
    """Discover actions (sub-folders) and their sequences; clear errors naming the path."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder does not exist (expected DATA/<action>/<sequence>)")
    actions, seqs = [], []
    subs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if subs and all(_is_scene_folder(s) for s in subs):
        return _scene_dataset(root, subs, min_actions)
    for sub in subs:
        found = [SequenceRef(p, sub.name, p.stem)
                 for p in sorted(sub.iterdir()) if not p.name.startswith(".") and is_sequence(p)]
        if not found:
            raise DatasetError(f"{sub}: action folder holds no sequence (videos {', '.join(VIDEO_EXTS)} "
                               f"or folders of {', '.join(IMAGE_EXTS)} images)")
        actions.append(sub.name)
        seqs.extend(found)
    if not actions:
        raise DatasetError(f"{root}: no action folders; expected DATA/<action>/<sequence>.avi|mp4|mkv "
                           "or DATA/<action>/<sequence>/<frames>.png")
    if len(actions) < min_actions:
        raise DatasetError(f"{root}: only one action ({actions[0]!r}); need at least {min_actions} "
                           "action folders to learn to tell them apart")
    manifest = None
    mpath = root / "manifest.json"
    if mpath.is_file():
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{mpath}: unreadable manifest ({exc})") from None
        seqs = _manifest_scenes(root, seqs, manifest)
    return Dataset(root, tuple(actions), seqs, manifest)


def _is_scene_folder(folder: Path) -> bool:
    """``DATA/<scene>/``: holds no sequence itself, only folders that hold sequences."""
    inner = [p for p in folder.iterdir() if not p.name.startswith(".")]
    return (bool(inner) and not any(is_sequence(p) for p in inner)
            and any(p.is_dir() and any(is_sequence(q) for q in p.iterdir()) for p in inner))


def _scene_dataset(root: Path, scenes: list[Path], min_actions: int) -> Dataset:
    """``DATA/<scene>/<action>/<sequence>``: the actions are the union over the scenes."""
    seqs = []
    for scene in scenes:
        for sub in sorted(p for p in scene.iterdir() if p.is_dir() and not p.name.startswith(".")):
            seqs.extend(SequenceRef(p, sub.name, p.stem, scene.name)
                        for p in sorted(sub.iterdir()) if not p.name.startswith(".") and is_sequence(p))
    actions = tuple(sorted({s.action for s in seqs}))
    if len(actions) < min_actions:
        raise DatasetError(f"{root}: scene folders hold only the action(s) {list(actions)}; need at least "
                           f"{min_actions} (DATA/<scene>/<action>/<sequence>)")
    return Dataset(root, actions, seqs, None)


def _manifest_scenes(root: Path, seqs: list[SequenceRef], manifest: object) -> list[SequenceRef]:
    """The manifest's ``files: [{file, scene}, ...]`` scene of each sequence it names."""
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, list):
        return seqs
    scene = {str(f["file"]): str(f["scene"]) for f in files
             if isinstance(f, dict) and "file" in f and f.get("scene") is not None}
    if not scene:
        return seqs
    return [SequenceRef(s.path, s.action, s.name, scene.get(s.path.relative_to(root).as_posix()))
            for s in seqs]


def _to_grey(img: np.ndarray, where: str) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            raise DatasetError(f"{where}: unsupported pixel type {img.dtype}")
    return img


def iter_frames(path: str | os.PathLike, stride: int = 1, *, whole: bool = False) -> Iterator[np.ndarray]:
    """Source frames 0, stride, 2*stride, ... of a video file or image folder, grey uint8
    (H, W). Skipped video frames are only grabbed, not decoded into images. With ``whole``,
    a video whose decoding stops before the frame count its container declares raises
    BadSequence ``damaged`` at its end (OpenCV stops silently at a cut or a broken frame:
    an AVI cut in half reads as a shorter whole)."""
    if stride < 1:
        raise DatasetError(f"stride={stride}: must be >= 1")
    path = Path(path)
    if path.is_dir():
        files = _image_files(path)
        if not files:
            raise DatasetError(f"{path}: folder holds no {', '.join(IMAGE_EXTS)} images")
        for f in files[::stride]:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise BadSequence(f, "unreadable", "unreadable image")
            yield _to_grey(img, str(f))
        return
    if not path.is_file():
        raise DatasetError(f"{path}: no such video file or frame folder")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise BadSequence(path, "unreadable", "OpenCV cannot open this video (damaged, not a video, "
                                              "or a codec this OpenCV lacks)")
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    n = 0
    try:
        i = 0
        while True:
            if i % stride:
                if not cap.grab():
                    break
            else:
                ok, img = cap.read()
                if not ok:
                    break
                n += 1
                yield _to_grey(img, str(path))
            i += 1
    finally:
        cap.release()
    if n == 0:
        raise BadSequence(path, "unreadable", "video has no readable frames")
    # An AVI's index is exact; other containers may estimate their count from the duration.
    slack = 0 if path.suffix.lower() == ".avi" else max(1, declared // 100)
    if whole and declared > 0 and i < declared - slack:
        raise BadSequence(path, "damaged", f"the video holds {declared} frames but decoding stops "
                                           f"after {i} (cut short or damaged)")


def read_frames(path: str | os.PathLike, stride: int = 1, max_frames: int | None = None, *,
                whole: bool = False) -> np.ndarray:
    """Source frames 0, stride, 2*stride, ... as (T, H, W) uint8 (``whole``: as iter_frames)."""
    frames: list[np.ndarray] = []
    for img in iter_frames(path, stride, whole=whole):
        if frames and img.shape != frames[0].shape:
            raise BadSequence(path, "damaged", f"frame {len(frames) * stride} has shape {img.shape}, "
                                               f"earlier frames {frames[0].shape}")
        frames.append(img)
        if max_frames is not None and len(frames) >= max_frames:
            break
    return np.stack(frames)


def source_fps(path: str | os.PathLike) -> float | None:
    """The frame rate a video file declares (None for image folders or unknown)."""
    path = Path(path)
    if path.is_dir():
        return None
    cap = cv2.VideoCapture(str(path))
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return float(fps) if fps and fps > 0 else None


MAX_VIDEO_FPS = 1000.0
MIN_VIDEO_FPS = 0.01      # OpenCV refuses to open a writer at 0.001 fps


class VideoWriter:
    """Grey uint8 frames of one shape, one at a time, to a lossless FFV1 AVI (read back
    bit-identical by ``read_frames``).

    Two ways OpenCV's writer loses frames without an error, guarded here: a frame of another
    size is dropped (so the shape is checked), and above 1000 fps the AVI muxer drops frames
    (docs/performance.md, *The recorder*). Faster
    sources are written declaring ``MAX_VIDEO_FPS``, slower than ``MIN_VIDEO_FPS`` (a
    time-lapse; OpenCV will not open a writer at 0.001 fps) declaring that; ``self.fps`` is
    what the file declares. And a full disk: every write fails and nothing says so (200
    frames written, the file decodes to 29), so ``close`` checks the file it finished
    (``check_video``) and raises DatasetError when it holds less than was written into it."""

    def __init__(self, path: str | Path, fps: float, shape: tuple[int, int]) -> None:
        self.path = Path(path)
        self.shape = (int(shape[0]), int(shape[1]))
        self.n_frames = 0
        self._closed = False
        if not np.isfinite(fps) or fps <= 0:
            raise DatasetError(f"{self.path}: frame rate {fps!r} must be a positive number")
        self.fps = min(max(float(fps), MIN_VIDEO_FPS), MAX_VIDEO_FPS)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        h, w = self.shape
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*_FOURCC), self.fps,
                                       (w, h), isColor=False)
        if not self._writer.isOpened():
            raise DatasetError(f"{self.path}: OpenCV cannot open an {_FOURCC} video writer here")

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != self.shape or frame.dtype != np.uint8:
            raise DatasetError(f"{self.path}: frame {frame.shape} {frame.dtype}, this video holds "
                               f"{self.shape} uint8")
        self._writer.write(np.ascontiguousarray(frame))
        self.n_frames += 1

    def close(self, *, check: bool = True) -> None:
        """Finish the file; with ``check`` (unless a file about to be deleted) raise
        DatasetError if it is not whole. Closing again does nothing."""
        if self._closed:
            return
        self._closed = True
        self._writer.release()
        if check:
            check_video(self.path, self.n_frames)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(check=exc_type is None)   # an error on its way says more than the file


def check_video(path: str | Path, n_frames: int) -> None:
    """Raise DatasetError unless the AVI at ``path`` holds ``n_frames`` frames whole. OpenCV's
    writer fails silently (a full disk: 200 frames written, the file decodes to 29). Two cheap
    checks (cheaper than decoding the last frame back, OpenCV's seek being slow):
    the file is exactly the RIFF chunks its headers announce (the muxer writes their sizes at
    the close, from what it believes it wrote), and the file's index lists every frame."""
    path = Path(path)
    try:
        size, pos = path.stat().st_size, 0
        with open(path, "rb") as fh:
            while pos < size:            # RIFF 'AVI ', then 'AVIX' chunks past 1 GB (OpenDML)
                fh.seek(pos)
                head = fh.read(12)
                if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] not in (b"AVI ", b"AVIX"):
                    break
                pos += 8 + int.from_bytes(head[4:8], "little")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read the video back ({exc.strerror or exc})") from None
    if pos != size:
        raise DatasetError(f"{path}: the video file is {size} bytes, its headers say {pos} "
                           "(a full disk?)")
    cap = cv2.VideoCapture(str(path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    if n != n_frames:
        raise DatasetError(f"{path}: the video holds {n} of its {n_frames} frames (a full disk?)")


def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Write ``(T, H, W)`` uint8 grey frames to ``path`` as lossless FFV1 AVI at ``fps``
    (read back bit-identical by ``read_frames``); returns the path."""
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise DatasetError(f"{path}: need (T, H, W) uint8 frames, got {frames.shape} {frames.dtype}")
    with VideoWriter(path, fps, frames.shape[1:]) as writer:
        for frame in frames:
            writer.write(frame)
    return writer.path
