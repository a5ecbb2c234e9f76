"""The session recording file format (version 1), see docs/recording.md.

One recording is one append-only file (``*.orbitrec``)::

    b"ORBITREC1\\n"                      magic + format version
    record*                               each: 4-byte big-endian length L, then L bytes of
                                          UTF-8 JSON; if the JSON has "nbytes": N, N raw
                                          bytes follow (a JPEG frame)

The first record is the header (``"kind": "header"``). Every later record is an event
with a ``"kind"`` and a monotonic time ``"t"`` (seconds, the server's clock; only
differences matter). Frames are content-addressed: a JPEG identical to one already in
the file is written once (``"sha"`` + ``"nbytes"``) and referred to by ``"sha"`` alone
afterwards, so static scenes do not blow up the file.

Append-only with length prefixes means a server killed mid-write leaves a readable file:
the reader stops at the first incomplete record and says so (``truncated``).
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

MAGIC = b"ORBITREC1\n"
FORMAT_VERSION = 1
"""Bumped when a record changes meaning; readers refuse versions they do not know."""
_LEN = struct.Struct(">I")
MAX_RECORD_JSON = 64 * 1024 * 1024
"""A length prefix above this is corruption, not a record."""


class RecordingError(ValueError):
    """A recording file that cannot be read (the message says where and why)."""


class RecordingWriter:
    """Appends records to one recording file; thread-safe, flushed after every record."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO | None = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self._known: set[str] = set()
        self.frames_written = 0
        self.bytes_written = 0
        self._fh.write(MAGIC)
        self.write({"kind": "header", "format_version": FORMAT_VERSION, **header})

    def write(self, record: dict[str, Any], payload: bytes | None = None) -> None:
        """Append one record (and its raw payload)."""
        rec = dict(record)
        if payload is not None:
            sha = hashlib.sha256(payload).hexdigest()[:32]
            rec["sha"] = sha
            if sha in self._known:
                payload = None
            else:
                rec["nbytes"] = len(payload)
        data = json.dumps(rec, separators=(",", ":"), allow_nan=False).encode("utf-8")
        with self._lock:
            if self._fh is None:
                return
            self._fh.write(_LEN.pack(len(data)) + data)
            if payload is not None:
                self._fh.write(payload)
                self._known.add(rec["sha"])
                self.frames_written += 1
            self.bytes_written += 4 + len(data) + (len(payload) if payload is not None else 0)
            self._fh.flush()

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.flush()
                os.fsync(self._fh.fileno())
                self._fh.close()
                self._fh = None


@dataclass
class Recording:
    """A recording read back: its header, its events in order, and the frame bytes by sha."""

    path: Path
    header: dict[str, Any]
    events: list[dict[str, Any]]
    frames: dict[str, bytes] = field(default_factory=dict)
    truncated: bool = False
    """True when the file ends inside a record (e.g. the server was killed while writing)."""

    @property
    def protocol(self) -> dict[str, Any]:
        return self.header["protocol"]

    def frame_bytes(self, event: dict[str, Any]) -> bytes:
        try:
            return self.frames[event["sha"]]
        except KeyError:
            raise RecordingError(
                f"{self.path}: frame {event.get('seq')} refers to missing data {event.get('sha')!r}"
            ) from None


def read_recording(path: str | Path) -> Recording:
    """Read a whole recording; raises RecordingError with the reason if it is not one."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as e:
        raise RecordingError(f"{path}: cannot read recording ({e.strerror})") from None
    if not blob.startswith(MAGIC):
        if blob.startswith(b"ORBITREC"):
            raise RecordingError(
                f"{path}: recording format {blob[8:9]!r} is not supported "
                f"(this reader knows version {FORMAT_VERSION})"
            )
        raise RecordingError(f"{path}: not an ORBIT recording (bad magic)")
    pos, records, frames, truncated = len(MAGIC), [], {}, False
    while pos < len(blob):
        if pos + 4 > len(blob):
            truncated = True
            break
        (n,) = _LEN.unpack_from(blob, pos)
        if n > MAX_RECORD_JSON:
            raise RecordingError(f"{path}: corrupt record length {n} at byte {pos}")
        if pos + 4 + n > len(blob):
            truncated = True
            break
        try:
            rec = json.loads(blob[pos + 4 : pos + 4 + n])
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RecordingError(f"{path}: corrupt record at byte {pos}: {e}") from None
        pos += 4 + n
        nbytes = rec.get("nbytes")
        if nbytes is not None:
            if pos + nbytes > len(blob):
                truncated = True
                break
            frames[rec["sha"]] = blob[pos : pos + nbytes]
            pos += nbytes
        records.append(rec)
    if not records or records[0].get("kind") != "header":
        raise RecordingError(f"{path}: the first record is not a header")
    header = records[0]
    if header.get("format_version") != FORMAT_VERSION:
        raise RecordingError(
            f"{path}: recording format version {header.get('format_version')!r} "
            f"is not supported (this reader knows {FORMAT_VERSION})"
        )
    return Recording(path, header, records[1:], frames, truncated)
