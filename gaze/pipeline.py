"""One webcam frame in, one 128-D command vector (or a typed "no face" / "invalid frame") out.

    pipe = GazePipeline(featurizer="appearance")      # one per participant (stateful tracker)
    result = pipe.process(jpeg_bytes)                 # or a BGR / grey uint8 array
    if result.ok:
        x_t = result.features                         # (128,) float32

``process`` never raises on bad input: a live session must survive a broken frame. It
returns ``status="invalid_frame"`` with a reason for input that is not a usable image, and
``status="no_face"`` when no face is found.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from gaze.featurizers import FEATURE_DIM, Featurizer, make_featurizer
from gaze.frames import FrameLimits, InvalidFrame, decode_frame
from gaze.inputs import GazeInputs
from gaze.tracking import Box, FaceTracker, Point, Pyramid, TrackerConfig

log = logging.getLogger(__name__)

Status = Literal["ok", "no_face", "invalid_frame"]


@dataclass
class GazeResult:
    """What one frame gave."""

    status: Status
    """"ok", "no_face" or "invalid_frame"."""
    features: np.ndarray | None = None
    """(128,) float32 when ok, else None."""
    reason: str = ""
    """Why the frame gave no features ("" when ok)."""
    face_box: Box | None = None
    """(x, y, w, h) of the face in the input frame's pixels."""
    eyes: tuple[Point, Point] | None = None
    """Centres of the subject's left and right eye, input frame pixels."""
    eyes_detected: int = 0
    """How many eyes the Haar eye cascade found when the current track started (0-2)."""
    event: str = ""
    """What the tracker did: 'acquired', 'tracked' or 'verified'."""
    frame_size: tuple[int, int] | None = None
    """(width, height) of the decoded frame."""
    timings: dict[str, float] = field(default_factory=dict)
    """Milliseconds: decode, detect, featurize, total."""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        """JSON-able form (features as a list of floats)."""
        return {
            "status": self.status,
            "features": None if self.features is None else [float(v) for v in self.features],
            "reason": self.reason,
            "face_box": None if self.face_box is None else [float(v) for v in self.face_box],
            "eyes": None if self.eyes is None else [[float(a), float(b)] for a, b in self.eyes],
            "eyes_detected": self.eyes_detected,
            "event": self.event,
            "frame_size": None if self.frame_size is None else list(self.frame_size),
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
        }


@dataclass
class PipelineConfig:
    """Settings of :class:`GazePipeline`."""

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """Face/eye detection and tracking."""
    limits: FrameLimits = field(default_factory=FrameLimits)
    """What the decoder accepts (sizes, bytes)."""
    eye_box_fraction: float = 0.3
    """Side of the square iTracker eye crop, as a fraction of the face width."""


class GazePipeline:
    """Decode -> detect/track face and eyes -> featurize. One per participant / camera stream.

    Args:
        featurizer: a name for :func:`gaze.make_featurizer` or a :class:`Featurizer` instance
            (share one instance between pipelines to load network weights once).
        config: detection, tracking and decoding settings.
        **featurizer_kwargs: passed to :func:`make_featurizer` when ``featurizer`` is a name.
    """

    def __init__(
        self,
        featurizer: str | Featurizer = "appearance",
        config: PipelineConfig | None = None,
        **featurizer_kwargs,
    ):
        self.config = config or PipelineConfig()
        if isinstance(featurizer, str):
            featurizer = make_featurizer(featurizer, **featurizer_kwargs)
        elif featurizer_kwargs:
            raise TypeError("featurizer_kwargs only apply when featurizer is given by name")
        self.featurizer = featurizer
        self.tracker = FaceTracker(self.config.tracker)
        # The tracker is stateful: concurrent calls on one pipeline are serialised (one
        # participant's frames are a sequence anyway). Different pipelines run in parallel.
        self._lock = threading.Lock()

    def reset(self) -> None:
        """Forget the tracked face (e.g. between participants or after a camera switch)."""
        with self._lock:
            self.tracker.reset()

    def process(self, frame: bytes | bytearray | memoryview | np.ndarray) -> GazeResult:
        """Features of one frame: JPEG/PNG bytes or a BGR (or grey) uint8 array. Never raises."""
        with self._lock:
            return self._process(frame)

    def _process(self, frame: bytes | bytearray | memoryview | np.ndarray) -> GazeResult:
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        try:
            try:
                decoded = decode_frame(
                    frame, want_color=self.featurizer.needs_color, limits=self.config.limits
                )
            except InvalidFrame as exc:
                timings["total"] = (time.perf_counter() - t0) * 1e3
                return GazeResult("invalid_frame", reason=str(exc), timings=timings)
            t1 = time.perf_counter()
            timings["decode"] = (t1 - t0) * 1e3
            pyramid = Pyramid(decoded.gray)
            obs = self.tracker.update(pyramid)
            t2 = time.perf_counter()
            timings["detect"] = (t2 - t1) * 1e3
            to_input = float(decoded.downscale)  # report boxes in the caller's pixel units
            if obs is None:
                timings["total"] = (t2 - t0) * 1e3
                return GazeResult(
                    "no_face",
                    reason="no face found in the frame",
                    frame_size=_scaled(decoded.size, to_input),
                    timings=timings,
                )
            inputs = GazeInputs(
                gray=pyramid,
                bgr=decoded.bgr,
                face_box=obs.box,
                eyes=obs.eyes,
                match_score=obs.match_score,
                eye_box_fraction=self.config.eye_box_fraction,
            )
            features = np.asarray(self.featurizer(inputs), dtype=np.float32)
            if features.shape != (FEATURE_DIM,) or not np.all(np.isfinite(features)):
                raise RuntimeError(f"featurizer returned {features.shape} / non-finite values")
            t3 = time.perf_counter()
            timings["featurize"] = (t3 - t2) * 1e3
            timings["total"] = (t3 - t0) * 1e3
            return GazeResult(
                "ok",
                features=features,
                face_box=tuple(v * to_input for v in obs.box),  # type: ignore[arg-type]
                eyes=tuple((x * to_input, y * to_input) for x, y in obs.eyes),  # type: ignore[arg-type]
                eyes_detected=obs.eyes_detected,
                event=obs.event,
                frame_size=_scaled(decoded.size, to_input),
                timings=timings,
            )
        except Exception as exc:  # noqa: BLE001 - a broken frame must not end a live session
            log.exception("gaze pipeline failed on a frame")
            self.tracker.reset()
            timings["total"] = (time.perf_counter() - t0) * 1e3
            return GazeResult(
                "invalid_frame",
                reason=f"processing failed: {type(exc).__name__}: {exc}",
                timings=timings,
            )


def _scaled(size: tuple[int, int], k: float) -> tuple[int, int]:
    return int(round(size[0] * k)), int(round(size[1] * k))
