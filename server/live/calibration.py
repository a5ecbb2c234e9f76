"""Calibration of the directional interface: look at each target in turn, N frames each.

Paper (Sec. 4): "asking the user to look at the left, right, top, and bottom portions of
the screen one by one, recording 20 webcam images for each location, and training a 2D
gaze position estimator". Frames only count once `settle_s` has passed after a target
appears (time for the eyes to get there); frames without a face do not count.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from interface.users.base import CALIBRATION_DIRECTIONS, CALIBRATION_TARGETS

# The NAV_ACTIONS index of each target (0 right, 1 up, 2 left, 3 down), which is also the
# action the directional interface takes when the estimated gaze falls on that side, and
# its screen position in [-1, 1]^2 (x right, y up): both from interface.users.base.
TARGET_LABELS: dict[str, int] = dict(CALIBRATION_TARGETS)
TARGET_POSITIONS: dict[str, tuple[float, float]] = {
    name: (float(CALIBRATION_DIRECTIONS[i][0]), float(CALIBRATION_DIRECTIONS[i][1]))
    for name, i in TARGET_LABELS.items()
}
VALIDATION_INSET = 0.7
"""Validation targets sit this far out (not on the calibration targets' own spots), so the
accuracy says how well the fitted estimator generalises, not how well it memorised."""


@dataclass
class CalibrationRun:
    """An in-progress calibration: which target is shown and the samples collected so far."""

    directions: tuple[str, ...]
    frames_per_target: int
    settle_s: float
    index: int = 0
    """Which target (into `directions`) is being shown."""
    shown_at: float = field(default_factory=time.monotonic)
    features: list[np.ndarray] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)
    positions: list[tuple[float, float]] = field(default_factory=list)
    collected_for_target: int = 0
    validation: tuple[str, ...] = ()
    """Validation targets, shown after `directions`; their frames are only decoded."""
    validation_frames: int = 0
    """Frames per validation target (0: frames_per_target)."""
    val_features: list[np.ndarray] = field(default_factory=list)
    val_labels: list[int] = field(default_factory=list)

    @property
    def in_validation(self) -> bool:
        return self.index >= len(self.directions)

    @property
    def direction(self) -> str:
        if self.in_validation:
            return self.validation[self.index - len(self.directions)]
        return self.directions[self.index]

    @property
    def finished(self) -> bool:
        return self.index >= len(self.directions) + len(self.validation)

    @property
    def fit_finished(self) -> bool:
        """All calibration (fitting) targets are done; validation may follow."""
        return self.index >= len(self.directions)

    @property
    def needed(self) -> int:
        if self.in_validation:
            return self.validation_frames or self.frames_per_target
        return self.frames_per_target

    def target_message(self) -> dict:
        pos = np.asarray(TARGET_POSITIONS[self.direction], float)
        if self.in_validation:
            return {
                "direction": self.direction,
                "position": (pos * VALIDATION_INSET).tolist(),
                "index": self.index - len(self.directions),
                "of": len(self.validation),
                "frames": self.needed,
                "settle_s": self.settle_s,
                "validation": True,
            }
        return {
            "direction": self.direction,
            "position": pos.tolist(),
            "index": self.index,
            "of": len(self.directions),
            "frames": self.frames_per_target,
            "settle_s": self.settle_s,
        }

    def offer(self, features: np.ndarray, received_at: float) -> bool:
        """Add one face frame's features if the current target is collecting; True if used."""
        if self.finished or received_at < self.shown_at + self.settle_s:
            return False
        f = np.asarray(features, np.float32).copy()
        if self.in_validation:
            self.val_features.append(f)
            self.val_labels.append(TARGET_LABELS[self.direction])
        else:
            self.features.append(f)
            self.labels.append(TARGET_LABELS[self.direction])
            self.positions.append(TARGET_POSITIONS[self.direction])
        self.collected_for_target += 1
        return True

    def target_complete(self) -> bool:
        return self.collected_for_target >= self.needed

    def advance(self, now: float | None = None) -> None:
        """Show the next target; `now` is the session clock (replay gives its own)."""
        self.index += 1
        self.collected_for_target = 0
        self.shown_at = time.monotonic() if now is None else now

    def validation_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(features (M, 128), labels (M,)) of the validation targets."""
        if not self.val_features:
            return np.zeros((0, 0), np.float32), np.zeros(0, np.int64)
        return np.stack(self.val_features).astype(np.float32), np.asarray(self.val_labels, np.int64)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(features (N, 128), positions (N, 2), labels (N,))."""
        return (
            np.stack(self.features).astype(np.float32),
            np.asarray(self.positions, np.float32),
            np.asarray(self.labels, np.int64),
        )
