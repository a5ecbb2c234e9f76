"""SessionRecorder: what a live session writes into its recording (opt-in, personal data).

The live session (server/live/session.py) calls these hooks; each becomes one record
of server/recording/format.py. Events are written in the order they took effect in the
session (a text message when its handling ended, a frame when its features were ready),
which is the order `orbit replay` sends them back in.
"""

from __future__ import annotations

import base64
import logging
import os
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from server.recording.format import RecordingWriter

log = logging.getLogger("orbit.server.recording")

NOT_RECORDED = frozenset({"frame_ack", "pong"})
"""Outgoing message kinds left out of recordings (one per frame / ping: noise for a replay)."""


def features_b64(features: np.ndarray | None) -> str | None:
    if features is None:
        return None
    return base64.b64encode(np.asarray(features, np.float32).tobytes()).decode("ascii")


def features_from_b64(text: str | None) -> np.ndarray | None:
    if text is None:
        return None
    return np.frombuffer(base64.b64decode(text), np.float32)


class SessionRecorder:
    """Records one participant's live session (all connections while the server runs)."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.writer = RecordingWriter(path, header)
        self.path = self.writer.path
        self.failed = False

    def _write(self, record: dict[str, Any], payload: bytes | None = None) -> None:
        # A full disk must not stop the study: the recording is extra, the store is what counts.
        if self.failed:
            return
        try:
            self.writer.write(record, payload)
        except (OSError, ValueError) as e:
            self.failed = True
            log.error("recording %s stopped: %s", self.path, e)

    def connected(self, t: float) -> None:
        self._write({"kind": "connect", "t": t, "wall": time.time()})

    def disconnected(self, t: float) -> None:
        self._write({"kind": "disconnect", "t": t, "wall": time.time()})

    def frame(
        self, seq: int, t: float, done: float, data: bytes, status: str, features: np.ndarray | None
    ) -> None:
        """A frame whose processing finished (status ok | no_face | invalid_frame)."""
        self._write(
            {
                "kind": "frame",
                "seq": seq,
                "t": t,
                "done": done,
                "status": status,
                "features": features_b64(features),
            },
            data,
        )

    def frame_skipped(self, seq: int, t: float, status: str, nbytes: int) -> None:
        """A frame answered at once (dropped while busy, or too large): it changed nothing."""
        self._write({"kind": "frame_skipped", "seq": seq, "t": t, "status": status, "size": nbytes})

    def text(self, t: float, text: str) -> None:
        self._write({"kind": "text", "t": t, "text": text})

    def tick(self, t: float) -> None:
        self._write({"kind": "tick", "t": t})

    def sent(self, t: float, message: dict[str, Any]) -> None:
        if message.get("type") in NOT_RECORDED:
            return
        self._write({"kind": "sent", "t": t, "msg": message})

    def close(self) -> None:
        self.writer.close()


def recording_path(root: Path, study_id: int, code: str) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path(root) / f"study-{study_id}" / f"{code}-{stamp}-{os.getpid()}.orbitrec"


def open_recorder(ctx: Any, ref: Any, protocol: Any) -> SessionRecorder | None:
    """A recorder if this study keeps raw frames (protocol.record_frames or the server's
    --record-frames), else None: by default only features are kept (in the store)."""
    settings = ctx.settings
    if not (getattr(protocol, "record_frames", False) or getattr(settings, "record_frames", False)):
        return None
    root = getattr(settings, "recordings_dir", None) or Path(settings.runs_dir) / "recordings"
    header = {
        "created": datetime.now(timezone.utc).isoformat(),
        "protocol": protocol.model_dump(mode="json"),
        "participant": {
            "code": ref.code,
            "study_id": ref.study_id,
            "index": ref.index,
            "order": list(ref.order),
        },
        "seeds": {
            "protocol_seed": protocol.seed,
            "episode_seed": "SeedSequence([protocol.seed, crc32(code), block, attempt])",
        },
        "settings": {
            k: getattr(settings, k, None)
            for k in (
                "control_hz",
                "stale_features_s",
                "max_frame_bytes",
                "featurizer",
                "control_clock",
                "inter_episode_s",
            )
        },
        "software": _versions(),
    }
    try:
        return SessionRecorder(recording_path(root, ref.study_id, ref.code), header)
    except OSError as e:
        log.error("cannot open a recording for %s: %s", ref.code, e)
        return None


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ("orbit-hmi", "opencv-python-headless", "numpy", "torch"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "?"
    return out
