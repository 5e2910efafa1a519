"""The project's file formats: versioned documents and append-only run logs, all msgpack.

This module imports only the standard library, numpy and msgpack, so every part of the
bundle (the robot laptop included) can read and write every file the others produce.

Encoding (``pack`` / ``unpack``)
    Plain msgpack (``use_bin_type=True``; maps may have non-string keys; tuples come back
    as lists) plus numpy support:

    * numpy arrays of a numeric or bool dtype, any shape (0-d and empty included), are
      stored as ``ExtType(NDARRAY_EXT, msgpack([dtype.str, list(shape), raw C-order bytes]))``.
      ``dtype.str`` (e.g. ``'<f8'``, ``'>i4'``, ``'|b1'``) records the byte order, so the
      array comes back bit-exact (NaN payloads, -0.0) on any machine.
    * numpy scalars (``np.float32``, ``np.int64``, ``np.bool_`` ...) become Python scalars.

Documents (``write_document`` / ``read_document``)
    One msgpack map ``{"format": kind, "version": version, "payload": payload}`` per file,
    e.g. BF-set files and learner checkpoints. Written atomically (temp file + rename).

Run logs (``LogWriter`` / ``read_log``)
    An append-only stream of msgpack maps, one per record, each with a ``"type"`` key. The
    first is the header ``{"type": "header", "format": LOG_FORMAT, "version": LOG_VERSION,
    ...}``. A log cut off by a crash or power loss stays readable up to its last complete
    record, and ``LogWriter(path, resume=True)`` trims the partial tail and carries on.
"""
from __future__ import annotations

import hashlib
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "FormatError", "NDARRAY_EXT", "pack", "unpack", "write_document", "read_document",
    "LOG_FORMAT", "LOG_VERSION", "LogWriter", "LogContents", "read_log", "file_digest",
]

NDARRAY_EXT = 1  # msgpack ext type code for numpy arrays; part of the on-disk format
LOG_FORMAT = "dcob-log"
LOG_VERSION = 1
_LOG_SUPPORTED_VERSIONS = (1,)
_ARRAY_KINDS = "biufc"  # bool, signed/unsigned int, float, complex: plain bytes, no pointers


class FormatError(ValueError):
    """Raised for any unreadable/malformed file. The message names the file, the problem and the fix."""


# ---------------------------------------------------------------------------------- encoding

def _default(obj: Any) -> Any:
    """msgpack ``default`` hook: encode numpy arrays and scalars, refuse everything else."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ARRAY_KINDS:
            raise TypeError(f"cannot pack a numpy array of dtype {obj.dtype} (kind {obj.dtype.kind!r}): "
                            "only numeric and bool arrays are supported; convert it first")
        # tobytes() always yields C order, also for transposed or strided views.
        meta = [obj.dtype.str, list(obj.shape), obj.tobytes(order="C")]
        return msgpack.ExtType(NDARRAY_EXT, msgpack.packb(meta, use_bin_type=True))
    if isinstance(obj, (np.bool_, np.integer, np.floating)):
        return obj.item()
    raise TypeError(f"cannot pack an object of type {type(obj).__module__}.{type(obj).__qualname__}")


def _ext_hook(code: int, data: bytes) -> Any:
    """msgpack ``ext_hook``: decode numpy arrays; leave unknown ext types as ``ExtType``."""
    if code != NDARRAY_EXT:
        return msgpack.ExtType(code, data)
    meta = msgpack.unpackb(data, raw=False)
    if not (isinstance(meta, list) and len(meta) == 3 and isinstance(meta[0], str)
            and isinstance(meta[1], list) and isinstance(meta[2], bytes)):
        raise ValueError("malformed numpy array extension payload")
    dtype_str, shape, raw = meta
    dtype = np.dtype(dtype_str)
    if dtype.kind not in _ARRAY_KINDS:
        raise ValueError(f"numpy array extension with unsupported dtype {dtype_str!r}")
    # copy(): frombuffer views the read-only bytes; callers expect a writable, aligned array.
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def pack(obj: Any) -> bytes:
    """Encode ``obj`` as msgpack bytes, with numpy arrays and scalars supported.

    Raises ``TypeError`` for objects that cannot be encoded (the message names the type).
    """
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Decode bytes produced by :func:`pack` (exactly one object, numpy arrays restored)."""
    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)


def _unpacker(size: int) -> msgpack.Unpacker:
    # The buffer limit must cover the whole file: the default (100 MiB) would reject big logs.
    return msgpack.Unpacker(ext_hook=_ext_hook, raw=False, strict_map_key=False,
                            max_buffer_size=max(size, 1024))


def _read_bytes(path: Path, what: str) -> bytes:
    """Read a whole file, turning a missing or empty file into a FormatError."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found; check the path, or create the {what} first") from None
    if not data:
        raise FormatError(f"{path}: file is empty (0 bytes), probably an interrupted write; "
                          f"delete it and regenerate the {what}")
    return data


def file_digest(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (hex): what a log derived from another names it by."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------------- documents

def write_document(path: str | os.PathLike, kind: str, version: int, payload: dict) -> None:
    """Write ``payload`` as a versioned document of format ``kind``, atomically.

    The bytes go to a temp file in the same directory, are fsync'ed and then renamed over
    ``path``, so a crash leaves either the old file or the new one, never a torn one.
    Parent directories are created. ``TypeError`` if the payload cannot be packed.
    """
    path = Path(path)
    data = pack({"format": kind, "version": version, "payload": payload})  # fail before touching disk
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    # Make the rename itself durable (POSIX only; some file systems refuse, which is harmless).
    if hasattr(os, "O_DIRECTORY"):
        try:
            fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass


def read_document(path: str | os.PathLike, kind: str, supported_versions: Iterable[int]) -> tuple[int, dict]:
    """Read a document written by :func:`write_document`; return ``(version, payload)``.

    Raises ``FormatError`` if the file is missing, empty, not msgpack, truncated, not a
    document, of another kind than ``kind``, or of a version not in ``supported_versions``.
    """
    path = Path(path)
    supported = sorted(set(supported_versions))
    data = _read_bytes(path, f"'{kind}' file")
    unpacker = _unpacker(len(data))
    unpacker.feed(data)
    try:
        doc = unpacker.unpack()
    except msgpack.OutOfData:
        raise FormatError(f"{path}: file is truncated ({len(data)} bytes, cut off mid-way); "
                          f"regenerate the '{kind}' file or restore it from a backup") from None
    except Exception as exc:  # any decode failure of untrusted bytes means "not our format"
        raise FormatError(f"{path}: not a msgpack document ({exc}); "
                          f"check that this is a '{kind}' file, or regenerate it") from None
    if not isinstance(doc, dict) or "format" not in doc:
        raise FormatError(f"{path}: not a document file (no \"format\" field at the top level); "
                          f"check that this is a '{kind}' file, or regenerate it")
    if doc["format"] != kind:  # checked before trailing bytes so a run log gets this message
        raise FormatError(f"{path}: is a {doc['format']!r} file, expected a {kind!r} file; "
                          "pass the right file")
    if unpacker.tell() != len(data):
        raise FormatError(f"{path}: unexpected data after byte {unpacker.tell()} (file is corrupted); "
                          f"regenerate the '{kind}' file or restore it from a backup")
    missing = [key for key in ("version", "payload") if key not in doc]
    if missing or not isinstance(doc["payload"], dict):
        problem = f"missing {', '.join(map(repr, missing))}" if missing else "payload is not a map"
        raise FormatError(f"{path}: malformed '{kind}' document ({problem}); regenerate the file")
    version = doc["version"]
    if isinstance(version, bool) or version not in supported:
        raise FormatError(f"{path}: version {version!r} is not supported by this onboard "
                          f"(supports {', '.join(map(str, supported))}); "
                          "upgrade the package or regenerate the file")
    return version, doc["payload"]


# -------------------------------------------------------------------------------------- logs

@dataclass(frozen=True)
class LogContents:
    """What :func:`read_log` could read from a run log."""

    header: dict          # the header record as stored (includes "type", "format", "version")
    records: list[dict]   # everything after the header, in order
    complete: bool        # False if the file ends with a partial record or garbage
    valid_bytes: int      # byte offset just after the last complete record
    problem: str | None   # why reading stopped early; None when complete


def _scan_log(path: Path) -> tuple[LogContents, bool]:
    """Read a log; also return whether it stopped on corruption (True) rather than a cut-off tail."""
    data = _read_bytes(path, "log")
    unpacker = _unpacker(len(data))
    unpacker.feed(data)
    fix = "it is not a readable run log; check the path, or start a new log at another path"
    try:
        header = unpacker.unpack()
    except msgpack.OutOfData:
        raise FormatError(f"{path}: the log header is truncated; {fix}") from None
    except Exception as exc:
        raise FormatError(f"{path}: the first record is not msgpack ({exc}); {fix}") from None
    if not (isinstance(header, dict) and header.get("type") == "header"
            and header.get("format") == LOG_FORMAT):
        raise FormatError(f"{path}: the first record is not a {LOG_FORMAT!r} header; {fix}")
    version = header.get("version")
    if isinstance(version, bool) or version not in _LOG_SUPPORTED_VERSIONS:
        raise FormatError(f"{path}: log version {version!r} is not supported by this onboard (supports "
                          f"{', '.join(map(str, _LOG_SUPPORTED_VERSIONS))}); upgrade the package")
    records: list[dict] = []
    valid = unpacker.tell()
    problem, corrupt = None, False
    while valid < len(data):
        where = f"at byte {valid} (record {len(records) + 1}, counting the header as record 0)"
        try:
            obj = unpacker.unpack()
        except msgpack.OutOfData:
            problem = f"truncated mid-record {where}; the records before it are intact"
            break
        except Exception as exc:
            problem, corrupt = f"undecodable bytes {where} ({exc}); the records before it are intact", True
            break
        if not (isinstance(obj, dict) and isinstance(obj.get("type"), str)):
            problem, corrupt = f"data that is not a log record {where}; the records before it are intact", True
            break
        records.append(obj)
        valid = unpacker.tell()
    return LogContents(header, records, problem is None, valid, problem), corrupt


def read_log(path: str | os.PathLike) -> LogContents:
    """Read a run log written by :class:`LogWriter`.

    A file cut off mid-record, or with garbage after some records, is not an error: the
    records up to that point are returned with ``complete=False`` and a ``problem`` text.
    Raises ``FormatError`` if the file is missing or empty, or its first record is not a
    supported header.
    """
    return _scan_log(Path(path))[0]


class LogWriter:
    """Append records to a run log; use as a context manager or call :meth:`close`.

    Each record is written with a single ``write`` and then flushed to the OS, so another
    process (or a crash) sees whole records, except possibly a partial last one. There is
    no fsync per record: the robot's 10 Hz control loop must not block on disk sync. Call
    :meth:`sync` at checkpoints to force the data to disk.

    ``resume=False`` creates a new log and refuses to overwrite a non-empty file.
    ``resume=True`` appends to an existing log: a partial last record (from a crash) is
    cut off, then a ``{"type": "resume", "truncated_bytes": n}`` record is written; the
    original header is kept and the ``header`` argument is ignored. A log with garbage in
    the middle is not resumed (that would discard data): ``FormatError``. On a missing or
    empty file, ``resume=True`` behaves like ``resume=False``. A new log appears at ``path``
    all at once, with its header and ``first_records`` (``(type, fields)`` pairs) on disk.
    """

    def __init__(self, path: str | os.PathLike, header: dict | None = None, *, resume: bool = False,
                 first_records: Iterable[tuple[str, dict]] = ()):
        self.path = Path(path)
        self._file = None
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists and not resume:
            raise FormatError(f"{self.path}: refusing to overwrite an existing log; "
                              "pass resume=True to append to it, or choose another path")
        if exists:
            contents, corrupt = _scan_log(self.path)
            if corrupt:
                raise FormatError(f"{self.path}: cannot resume, the log has {contents.problem}; inspect it, "
                                  f"or cut it there (truncate -s {contents.valid_bytes}) and resume again")
            truncated = self.path.stat().st_size - contents.valid_bytes
            if truncated:
                os.truncate(self.path, contents.valid_bytes)
            self._file = open(self.path, "ab")
            self.write("resume", truncated_bytes=truncated)
            return
        if header is None:
            raise ValueError(f"{self.path}: a header is required to start a new log")
        reserved = {"type", "format", "version"} & header.keys()
        if reserved:
            raise ValueError(f"header keys {sorted(reserved)} are reserved by the log format")
        record = {"type": "header", "format": LOG_FORMAT, "version": LOG_VERSION, **header}
        data = pack(record) + b"".join(pack({"type": kind, **fields}) for kind, fields in first_records)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Written aside, synced, then renamed: the log appears with its header and first records
        # or not at all, whatever moment a kill -9 comes (a run's first record is its resumable checkpoint).
        partial = self.path.with_name(self.path.name + ".partial")
        self._file = open(partial, "wb")
        self._file.write(data)
        self._file.flush()
        os.fsync(self._file.fileno())
        os.replace(partial, self.path)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has been called."""
        return self._file is None or self._file.closed

    def write(self, record_type: str, **fields: Any) -> None:
        """Append one record ``{"type": record_type, **fields}`` and flush it to the OS."""
        if self.closed:
            raise ValueError(f"{self.path}: write to a closed LogWriter")
        if not isinstance(record_type, str) or not record_type or record_type == "header":
            raise ValueError(f"invalid record type {record_type!r} (a non-empty str other than 'header')")
        if "type" in fields:
            raise ValueError("'type' is reserved for the record type; rename that field")
        data = pack({"type": record_type, **fields})  # pack first: a TypeError writes nothing
        self._file.write(data)  # one write per record, so a crash can cut off only the last one
        self._file.flush()

    def sync(self) -> None:
        """Force everything written so far to disk (``os.fsync``); slow, use at checkpoints."""
        if self.closed:
            raise ValueError(f"{self.path}: sync on a closed LogWriter")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        """Flush and close the file; calling it again does nothing."""
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
