"""The iTracker inputs of one frame: face crop, left/right eye crops and the 25x25 face grid.

Definitions follow Krafka et al. 2016 ("Eye Tracking for Everyone") and the GazeCapture
code (``code/faceGridFromFaceRect.m``, ``code/generateCrops.m``, ``pytorch/ITrackerData.py``):

* face crop: the (square) face-detector box, cropped with repeated edges where it leaves
  the frame, resized to 224x224, RGB. Our detector is OpenCV's Haar cascade; GazeCapture
  used the iOS detector and X2T dlib's, whose boxes are framed somewhat differently, so
  GazeCapture weights see a slightly different face crop than they were trained on.
* eye crops: a square box around each eye, resized to 224x224, RGB. GazeCapture used the
  iOS detector's eye boxes and X2T (the pipeline the ORBIT study used) a box of 5/3 x the
  dlib eye-landmark width; we have no landmarks, so the box is ``eye_box_fraction`` (0.3)
  of the face width, centred on the tracked eye anchor (about the same size).
* face grid: a 25x25 binary mask of the frame, 1 where the face box is. The frame is
  scaled to the grid per axis (scaleX = 25 / W, scaleY = 25 / H), cells from
  round(x * scaleX) for round(w * scaleX) cells, clipped to the grid, flattened row-major.
  (X2T first centre-crops the webcam frame to a square; GazeCapture does not. We follow
  GazeCapture.)

Crops are produced lazily, so a featurizer that needs only small grey eye patches never
pays for three 224x224 colour resamplings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from gaze.tracking import Box, Point, Pyramid

GRID_SIZE = 25
CROP_SIZE = 224


def _square_affine(centre: Point, side: float, out: int) -> np.ndarray:
    k = out / side
    cx, cy = centre
    return np.array([[k, 0.0, out / 2 - k * cx], [0.0, k, out / 2 - k * cy]], dtype=np.float64)


def _matlab_round(v: float) -> int:
    """MATLAB's round (halves away from zero), as in faceGridFromFaceRect.m; Python rounds to
    even."""
    return int(np.sign(v) * np.floor(abs(v) + 0.5))


def face_grid(box: Box, frame_size: tuple[int, int], grid: int = GRID_SIZE) -> np.ndarray:
    """(grid, grid) float32 mask, 1 where the face is (GazeCapture's faceGridFromFaceRect)."""
    width, height = frame_size
    sx, sy = grid / width, grid / height
    x_lo = _matlab_round(box[0] * sx)
    y_lo = _matlab_round(box[1] * sy)
    w = _matlab_round(box[2] * sx)
    h = _matlab_round(box[3] * sy)
    out = np.zeros((grid, grid), dtype=np.float32)
    x0, x1 = max(0, x_lo), min(grid, x_lo + w)
    y0, y1 = max(0, y_lo), min(grid, y_lo + h)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = 1.0
    return out


@dataclass
class GazeInputs:
    """Everything a featurizer may use about one frame (lazily cropped)."""

    gray: Pyramid
    """The frame in grey, with its pyramid."""
    bgr: np.ndarray | None
    """The frame in colour (None if the featurizer did not ask for colour)."""
    face_box: Box
    """Square face box (x, y, w, h), frame pixels."""
    eyes: tuple[Point, Point]
    """Centres of the subject's left and right eye, frame pixels."""
    match_score: float = 1.0
    """How well the tracker's template matched this frame (1.0 on a fresh detection)."""
    eye_box_fraction: float = 0.3
    """Side of the square eye crop, as a fraction of the face width."""
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def frame_size(self) -> tuple[int, int]:
        h, w = self.gray.levels[0].shape[:2]
        return int(w), int(h)

    @property
    def eye_side(self) -> float:
        return self.eye_box_fraction * self.face_box[2]

    def eye_boxes(self) -> tuple[Box, Box]:
        s = self.eye_side
        return tuple((x - s / 2, y - s / 2, s, s) for x, y in self.eyes)  # type: ignore[return-value]

    def face_grid(self, grid: int = GRID_SIZE) -> np.ndarray:
        return face_grid(self.face_box, self.frame_size, grid)

    def _color_crop(self, centre: Point, side: float, out: int) -> np.ndarray:
        if self.bgr is None:
            raise ValueError("colour crops need a colour frame (featurizer.needs_color = True)")
        affine = _square_affine(centre, side, out)
        # Webcam faces (~100-250 px) and eyes are upsampled to 224, so bilinear is enough.
        bgr_crop = cv2.warpAffine(
            self.bgr, affine, (out, out), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        return cv2.cvtColor(bgr_crop, cv2.COLOR_BGR2RGB)

    def face_crop(self, size: int = CROP_SIZE) -> np.ndarray:
        """(size, size, 3) uint8 RGB face crop."""
        key = ("face", size)
        if key not in self._cache:
            x, y, w, h = self.face_box
            self._cache[key] = self._color_crop((x + w / 2, y + h / 2), w, size)
        return self._cache[key]

    def eye_crop(self, which: int, size: int = CROP_SIZE) -> np.ndarray:
        """(size, size, 3) uint8 RGB crop of eye ``which`` (0 = subject's left, 1 = right)."""
        key = ("eye", which, size)
        if key not in self._cache:
            self._cache[key] = self._color_crop(self.eyes[which], self.eye_side, size)
        return self._cache[key]

    def eye_patch(
        self, which: int, out_size: tuple[int, int], box: tuple[float, float]
    ) -> np.ndarray:
        """Grey (h, w) uint8 patch around eye ``which``: a ``box`` = (width, height) region in face
        widths, resampled to ``out_size`` = (width, height) pixels (sub-pixel, edges repeated)."""
        key = ("patch", which, out_size, box)
        if key not in self._cache:
            fw = self.face_box[2]
            bw, bh = box[0] * fw, box[1] * fw
            kx, ky = out_size[0] / bw, out_size[1] / bh
            cx, cy = self.eyes[which]
            affine = np.array(
                [[kx, 0.0, out_size[0] / 2 - kx * cx], [0.0, ky, out_size[1] / 2 - ky * cy]],
                dtype=np.float64,
            )
            self._cache[key] = self.gray.warp(affine, out_size)
        return self._cache[key]
