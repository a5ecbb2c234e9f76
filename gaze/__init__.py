"""gaze/: one webcam image -> one 128-D command vector x_t (or a typed "no face").

Offline (OpenCV's bundled Haar cascades, no downloads) and real time on one CPU core
(~1.5-2.5 ms of CPU per tracked 640x480 JPEG frame, decode included; see
results/gaze/bench.json)::

    from gaze import GazePipeline
    pipe = GazePipeline(featurizer="appearance")   # one per participant: it tracks the face
    r = pipe.process(jpeg_bytes)                   # or a BGR uint8 array; never raises
    r.status        # "ok" | "no_face" | "invalid_frame"
    r.features      # (128,) float32 in [0, 1] when ok, else None
    r.reason, r.face_box, r.eyes, r.timings        # r.to_dict() is JSON-able

    from gaze import testing                       # real face frames for tests (skimage photo)
    frame = testing.face_frame(dx=0, dy=0, scale=1.0, gaze=(0, 0))   # BGR 640x480
    data = testing.jpeg(dx=30, gaze=(-1, 0))                         # JPEG bytes

Calibration from frames (fits ``interface.directional.GazeEstimator``) is in
``server/live/frame_calibration.py``: gaze/ imports nothing from interface/.
Modules: :mod:`gaze.frames` (decoding untrusted input), :mod:`gaze.tracking` (detection and
tracking), :mod:`gaze.inputs` (iTracker crops and face grid), :mod:`gaze.featurizers` (the
128-D layouts), :mod:`gaze.itracker` (the network), :mod:`gaze.benchmark`.
"""

from gaze.featurizers import (
    FEATURE_DIM,
    FEATURIZERS,
    AppearanceConfig,
    AppearanceFeaturizer,
    Featurizer,
    make_featurizer,
)
from gaze.frames import FrameLimits, InvalidFrame, decode_frame
from gaze.inputs import GazeInputs, face_grid
from gaze.pipeline import GazePipeline, GazeResult, PipelineConfig
from gaze.tracking import FaceObservation, FaceTracker, TrackerConfig

__all__ = [
    "FEATURE_DIM",
    "FEATURIZERS",
    "AppearanceConfig",
    "AppearanceFeaturizer",
    "FaceObservation",
    "FaceTracker",
    "Featurizer",
    "FrameLimits",
    "GazeInputs",
    "GazePipeline",
    "GazeResult",
    "InvalidFrame",
    "PipelineConfig",
    "TrackerConfig",
    "decode_frame",
    "face_grid",
    "make_featurizer",
]
