"""gaze/: one webcam image -> one 128-D command vector x_t (or a typed "no face").

Offline (OpenCV's bundled Haar cascades, no downloads) and real time on one CPU core.
See :mod:`gaze.pipeline` for the entry point, :mod:`gaze.featurizers` for the 128-D
layouts, :mod:`gaze.tracking` for detection/tracking and :mod:`gaze.testing` for real
face test frames.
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
