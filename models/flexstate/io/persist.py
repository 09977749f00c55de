"""The model file: one msgpack document, data only (never pickle), with a checksum.

Layout: an outer msgpack map ``{magic, format_version, sha256, body}`` where ``body`` is the
msgpack bytes of ``{method, config, actions, meta, arrays}`` (``method``: "paper", "flex" or
"events", and for "flex" a ``header`` with its config, polarity and stopping rule, for
"events" one with its config) and ``sha256`` its
digest. Format version 1 (no ``method``: always the paper's) still loads. Arrays are
``{dtype, shape, data}`` with little-endian raw bytes. Loading checks the magic, the version,
the digest, then every array's dtype and shape against the config, and fails with one
``ModelFileError`` naming the file and what to do.

Format version 3 adds what a model keeps of its training episodes to go on learning
(``flexstate.learning``): arrays ``train.<name>`` concatenated over the episodes,
``train.lengths``, and a ``training`` map ``{labels, online}`` in the body. Versions 1 and 2
(no episodes kept) still load; such a model learns on-line from what it is told.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from flexstate.errors import FlexstateError, ModelFileError
from flexstate.learning import TrainingSet
from flexstate.methods.method import Method, registry

__all__ = ["MAGIC", "FORMAT_VERSION", "save_model", "load_model", "read_header", "library_versions",
           "model_bytes", "model_from_bytes"]

MAGIC = "flexstate-model"
FORMAT_VERSION = 3
_READS = (1, 2, 3)
_DTYPES = {"float32": "<f4", "float64": "<f8", "int64": "<i8", "bool": "|b1"}


def library_versions() -> dict[str, str]:
    import cv2
    import sklearn

    return {"python": platform.python_version(), "numpy": np.__version__,
            "scikit-learn": sklearn.__version__, "opencv": cv2.__version__,
            "msgpack": ".".join(map(str, msgpack.version))}


class _Blob:
    """An array's data as the parts it is stored in (no copy): one contiguous little-endian
    array, or the per-episode arrays of a training set written one after the other."""

    def __init__(self, parts: list[np.ndarray]) -> None:
        self.parts = [memoryview(p).cast("B") for p in parts if p.size]
        self.nbytes = sum(len(p) for p in self.parts)


def _le(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    return np.ascontiguousarray(a, dtype=np.dtype(_DTYPES[a.dtype.name]))


def _enc(a: np.ndarray | list[np.ndarray], shape: tuple[int, ...] | None = None) -> dict[str, Any]:
    """An array (or the pieces of one of ``shape``, in order) as the file stores it."""
    parts = [_le(p) for p in (a if isinstance(a, list) else [a])]
    return {"dtype": parts[0].dtype.name, "shape": list(shape if shape is not None else parts[0].shape),
            "data": _Blob(parts)}


def _dec(d: Any, name: str) -> np.ndarray:
    if not isinstance(d, dict) or d.get("dtype") not in _DTYPES:
        raise ValueError(f"array {name!r} is malformed")
    shape = tuple(int(s) for s in d["shape"])
    a = np.frombuffer(d["data"], dtype=_DTYPES[d["dtype"]])
    if a.size != int(np.prod(shape)):
        raise ValueError(f"array {name!r} holds {a.size} values, its shape {shape} needs {int(np.prod(shape))}")
    return a.reshape(shape).astype(d["dtype"])


_CHUNK = 1 << 18   # written and hashed 256 KiB at a time


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else (b"\xde" + n.to_bytes(2, "big") if n < 1 << 16
                                             else b"\xdf" + n.to_bytes(4, "big"))


def _bin_header(n: int) -> bytes:
    return (b"\xc4" + n.to_bytes(1, "big") if n < 1 << 8 else b"\xc5" + n.to_bytes(2, "big") if n < 1 << 16
            else b"\xc6" + n.to_bytes(4, "big"))


def _pieces(value: Any, out: list[bytes | memoryview]) -> None:
    """msgpack of ``value`` as a list of pieces: maps and array data piece by piece, so that a
    big array is never copied into one bytes object (each copy holds the GIL and stalls the
    daemon's other threads: docs/performance.md, *Small costs behind choices in the code*)."""
    if isinstance(value, _Blob):
        out.append(_bin_header(value.nbytes))
        out.extend(value.parts)
    elif isinstance(value, dict):
        out.append(_map_header(len(value)))
        for k, v in value.items():
            out.append(msgpack.packb(k, use_bin_type=True))
            _pieces(v, out)
    else:
        out.append(msgpack.packb(value, use_bin_type=True))


def _document(model: Method) -> dict[str, Any]:
    doc_body: dict[str, Any] = {"method": model.method, "actions": list(model.actions), "meta": model.meta}
    cls = registry().get(model.method)
    if cls is None or not isinstance(model, cls):
        raise TypeError(f"cannot save a {type(model).__name__}: not a registered flexstate method")
    header, arrays = model.to_arrays()
    # The paper's files keep format 1's layout (its config in the body, no header), which
    # every flexstate reads; the others carry their header, and the config beside it for info.
    if model.method != "paper":
        doc_body["header"] = header
    doc_body["config"] = header["config"]
    encoded = {k: _enc(v) for k, v in arrays.items()}
    training = getattr(model, "training", None)
    if training is not None:
        header, parts = training.array_parts()
        doc_body["training"] = header
        for name, (shape, arrs) in parts.items():
            encoded[name] = _enc(arrs, shape)
    doc_body["arrays"] = encoded
    return doc_body


def _write(model: Method, fh: Any) -> None:
    """The model file, written to ``fh`` piece by piece: ``{magic, format_version, body,
    sha256}`` with the digest of the body computed as it is written."""
    body: list[bytes | memoryview] = []
    _pieces(_document(model), body)
    n = sum(len(p) for p in body)
    fh.write(_map_header(4))
    for k, v in (("magic", MAGIC), ("format_version", FORMAT_VERSION)):
        fh.write(msgpack.packb(k) + msgpack.packb(v))
    fh.write(msgpack.packb("body") + _bin_header(n))
    digest = hashlib.sha256()
    for p in body:
        for lo in range(0, len(p), _CHUNK):
            chunk = p[lo:lo + _CHUNK]
            digest.update(chunk)        # hashlib and write release the GIL for big chunks
            fh.write(chunk)
    fh.write(msgpack.packb("sha256") + msgpack.packb(digest.hexdigest()))


def model_bytes(model: Method) -> bytes:
    """The model file's bytes (what ``save_model`` writes)."""
    import io

    buf = io.BytesIO()
    _write(model, buf)
    return buf.getvalue()


def save_model(model: Method, path: str | os.PathLike) -> Path:
    """Write ``model`` to ``path`` atomically (a temporary file, fsync, then rename, then
    fsync of the folder: a reader or a crash never sees half a file, and after a crash the
    file is the previous version or this one)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            _write(model, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems do not sync folders; the rename is still atomic
    finally:
        os.close(fd)
    return path


def _outer(path: Path, raw: bytes | None = None) -> dict[str, Any]:
    hint = "retrain it with `flexstate train` or pass the right file"
    if raw is None:
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise ModelFileError(f"{path}: cannot read model file ({exc.strerror})") from None
    try:
        doc = msgpack.unpackb(raw, raw=False)
    except Exception:  # msgpack raises several types on garbage or truncation
        raise ModelFileError(f"{path}: not a flexstate model file (undecodable or truncated); {hint}") from None
    if not isinstance(doc, dict) or doc.get("magic") != MAGIC:
        raise ModelFileError(f"{path}: not a flexstate model file (no '{MAGIC}' header); {hint}")
    if doc.get("format_version") not in _READS:
        raise ModelFileError(f"{path}: model format version {doc.get('format_version')!r}, this flexstate "
                             f"reads versions {', '.join(map(str, _READS))}; {hint}")
    body = doc.get("body")
    if not isinstance(body, bytes) or hashlib.sha256(body).hexdigest() != doc.get("sha256"):
        raise ModelFileError(f"{path}: checksum mismatch, the file is damaged or was altered; {hint}")
    doc["body"] = msgpack.unpackb(body, raw=False)
    return doc


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The verified document: format version, digest, config, actions, meta, array shapes."""
    doc = _outer(Path(path))
    body = doc["body"]
    return {"format_version": doc["format_version"], "sha256": doc["sha256"],
            "method": body.get("method", "paper"), "config": body.get("config"), "actions": body.get("actions"), "meta": body.get("meta"),
            "arrays": {k: {"dtype": v.get("dtype"), "shape": v.get("shape")}
                       for k, v in (body.get("arrays") or {}).items()}}


def model_from_bytes(raw: bytes, where: str = "model bytes") -> Method:
    """A model from the bytes ``model_bytes`` gave (checked as a file is)."""
    return _load(Path(where), raw)


def load_model(path: str | os.PathLike) -> Method:
    """Load and validate a model file (any method); one ModelFileError for anything wrong."""
    return _load(Path(path), None)


def _training(body: dict[str, Any], arr: dict[str, np.ndarray], model: Any) -> None:
    """Attach the kept training episodes (format 3) to ``model``; raises ValueError."""
    header = body.get("training")
    if header is None:
        return
    if not isinstance(header, dict):
        raise ValueError("training episodes: not a map")
    model.training = TrainingSet.from_arrays(header, arr, model.training_shapes())


def _load(path: Path, raw: bytes | None) -> Method:
    body = _outer(path, raw)["body"]
    method = body.get("method", "paper")
    methods = registry()
    if method not in methods:
        known = ", ".join(repr(m) for m in sorted(methods))
        raise ModelFileError(f"{path}: model method {method!r} is unknown to this flexstate (it knows "
                             f"{known}); update flexstate or retrain the model")
    try:
        actions = [str(a) for a in body["actions"]]
        arr = {k: _dec(v, k) for k, v in body["arrays"].items()}
        # Files written before every method had a header kept the paper's config in the body.
        header = body.get("header") or {"config": body["config"]}
        model = methods[method].from_arrays(header, arr, actions, body.get("meta") or {})
        _training(body, arr, model)
        return model
    except FlexstateError as exc:
        raise ModelFileError(f"{path}: invalid model: {exc}") from None
    except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as exc:
        raise ModelFileError(f"{path}: invalid model contents ({exc}); retrain it with `flexstate train`") from None
