"""Calibration from webcam frames: frames labelled with screen targets -> the 2-D gaze position
estimator of the directional interface, and how good the fit is.

The paper calibrates once per session: the participant looks at the right, top, left and
bottom of the screen in turn, 20 webcam images each, and a 2-D gaze position estimator is
fitted on the command signals. The estimator is ``interface.directional.GazeEstimator``
(ridge regression on standardised features); this module only turns frames into the
labelled samples it needs and reports how good the fit is. It does not define a second
estimator. The live server collects its samples frame by frame (server/live/calibration.py);
this is the batch form, for a recording's frames at once. It joins gaze/ (frames -> features)
and interface/ (the estimator), so it lives here: gaze/ imports nothing from interface/.

Screen targets are in the directional interface's convention: unit directions with x to
the participant's right and **y up** (``interface.users.base.CALIBRATION_DIRECTIONS``,
0 right, 1 up, 2 left, 3 down), or any 2-D screen positions in that frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from interface.directional import GazeEstimator, direction_of
from interface.users.base import CALIBRATION_DIRECTIONS


def direction_targets(directions: Sequence[int]) -> np.ndarray:
    """(N, 2) screen targets for calibration directions (0 right, 1 up, 2 left, 3 down)."""
    d = np.asarray(directions, dtype=np.int64)
    if d.ndim != 1 or ((d < 0) | (d >= len(CALIBRATION_DIRECTIONS))).any():
        raise ValueError(f"directions must be a sequence of 0..3, got {directions!r}")
    return np.asarray(CALIBRATION_DIRECTIONS, dtype=np.float64)[d]


@dataclass
class CalibrationResult:
    """A fitted estimator and how it was obtained."""

    estimator: GazeEstimator
    """The fitted 2-D gaze position estimator (to_dict() for storage)."""
    features: np.ndarray
    """(N, D) the samples it was fitted on."""
    targets: np.ndarray
    """(N, 2) their screen targets."""
    frames_total: int = 0
    """Frames offered (0 when features were given directly)."""
    rejected: dict[str, int] = field(default_factory=dict)
    """Frames dropped, by status ("no_face", "invalid_frame")."""
    train_rmse: float = 0.0
    """Root mean square distance between fitted and target positions on the samples."""
    train_direction_accuracy: float | None = None
    """Fraction of samples whose estimated screen half is the target's (when targets are
    the 4 calibration directions)."""

    def to_dict(self) -> dict:
        return {
            "estimator": self.estimator.to_dict(),
            "n_samples": int(len(self.features)),
            "frames_total": self.frames_total,
            "rejected": dict(self.rejected),
            "train_rmse": self.train_rmse,
            "train_direction_accuracy": self.train_direction_accuracy,
        }


def calibrate_features(
    features: np.ndarray, targets: np.ndarray, alpha: float | None = None
) -> CalibrationResult:
    """Fit the estimator on labelled features (N, D) and targets (N, 2)."""
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64)
    if x.ndim != 2 or y.shape != (len(x), 2):
        raise ValueError(f"need features (N, D) and targets (N, 2); got {x.shape} and {y.shape}")
    if len(np.unique(y, axis=0)) < 2:
        raise ValueError("calibration needs samples for at least 2 different screen targets")
    estimator = GazeEstimator() if alpha is None else GazeEstimator(alpha=alpha)
    estimator.fit(x, y)
    fitted = estimator.predict(x)
    rmse = float(np.sqrt(((fitted - y) ** 2).sum(axis=1).mean()))
    acc = None
    dirs = np.asarray(CALIBRATION_DIRECTIONS, dtype=np.float64)
    if all((np.abs(dirs - t).sum(axis=1) < 1e-9).any() for t in np.unique(y, axis=0)):
        acc = float((direction_of(fitted) == direction_of(y)).mean())
    return CalibrationResult(
        estimator=estimator, features=x, targets=y, train_rmse=rmse, train_direction_accuracy=acc
    )


def calibrate_frames(
    frames: Iterable,
    targets: np.ndarray,
    pipeline=None,
    alpha: float | None = None,
    min_samples_per_target: int = 3,
) -> CalibrationResult:
    """Run calibration frames (JPEG bytes or BGR arrays, in recording order) through one
    :class:`~gaze.GazePipeline` and fit the estimator on those with a face.

    Args:
        frames: the calibration frames.
        targets: (N, 2) screen target of each frame.
        pipeline: the participant's pipeline (default: a new appearance pipeline). Use the same
            one afterwards for the session, so that the tracker's eye anchors stay the same.
        alpha: ridge penalty (default: GazeEstimator's).
        min_samples_per_target: fail if fewer usable frames than this remain for any target.
    """
    from gaze.pipeline import GazePipeline

    pipeline = pipeline or GazePipeline()
    y = np.asarray(targets, dtype=np.float64)
    feats, kept, rejected, n = [], [], {}, 0
    for i, frame in enumerate(frames):
        n += 1
        if i >= len(y):
            raise ValueError(f"more frames than targets ({len(y)})")
        r = pipeline.process(frame)
        if r.ok:
            feats.append(r.features)
            kept.append(y[i])
        else:
            rejected[r.status] = rejected.get(r.status, 0) + 1
    if n != len(y):
        raise ValueError(f"{n} frames but {len(y)} targets")
    if not feats:
        raise ValueError(f"no usable calibration frame: {rejected}")
    kept_y = np.asarray(kept)
    for t in np.unique(y, axis=0):
        count = int((np.abs(kept_y - t).sum(axis=1) < 1e-9).sum())
        if count < min_samples_per_target:
            raise ValueError(
                f"only {count} usable frames for target {t.tolist()} "
                f"(need {min_samples_per_target}); rejected: {rejected}"
            )
    result = calibrate_features(np.asarray(feats), kept_y, alpha=alpha)
    result.frames_total = n
    result.rejected = rejected
    return result
