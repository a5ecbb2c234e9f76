"""Featurizers: :class:`~gaze.inputs.GazeInputs` of one frame -> a 128-D command vector x_t.

One small interface (:class:`Featurizer`), chosen by name with :func:`make_featurizer`:

* ``"appearance"`` (default, no weights): eye appearance + pupil position + head position,
  layout below.
* ``"itracker"``: the iTracker network (Krafka et al. 2016) in torch; its 128-unit joint
  FC + ReLU layer is the feature, as in X2T / ORBIT. Needs a user-supplied checkpoint
  (see :mod:`gaze.itracker`).

Layout of the 128 ``appearance`` numbers (all in [0, 1], float32)
-----------------------------------------------------------------
Each eye is sampled as a grey patch 0.30 x 0.17 face widths around its tracked anchor,
resampled to 32 x 18 px, histogram-equalised (so lighting and skin tone drop out) and
inverted to "darkness" d in [0, 1] (iris/pupil ~1, sclera ~0).

=========  ==================================================================
index      meaning
=========  ==================================================================
0-47       subject's left eye: d averaged over a 6 x 8 grid (rows top to bottom,
           row-major; each cell 3 x 4 px): coarse eye appearance, where the iris is
48-95      subject's right eye: same
96, 97     left eye pupil centroid (x, y): centroid of max(d - 0.7, 0)^2, as a fraction
           of the patch width/height (0.5 = anchor)
98, 99     left eye darkest blob (x, y): arg-max of d blurred at iris scale, sub-pixel,
           as a fraction of the patch
100-103    right eye: the same four numbers
104-119    face grid at 4 x 4: the fraction of each of 16 frame cells covered by the face
           box (row-major), a continuous version of iTracker's 25 x 25 face grid
120, 121   face centre x / frame width, y / frame height
122        face width / frame width (distance to the camera)
123        eye-line tilt: 0.5 + atan2(dy, dx) / pi between the eyes' anchors (head roll)
124        eye anchor distance / face width
125, 126   midpoint of the eye anchors in the face box (u, v)
127        tracker match score (0..1; low = unreliable frame)
=========  ==================================================================

Indices 0-103 carry the eye-in-head gaze direction; 104-126 the head position, which
iTracker also feeds in (face grid) because gaze on the screen depends on both.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from gaze.inputs import GazeInputs
from gaze.tracking import subpixel_peak

FEATURE_DIM = 128

# Index ranges of the appearance layout (see module docstring).
LEFT_EYE_GRID = slice(0, 48)
RIGHT_EYE_GRID = slice(48, 96)
PUPIL_TERMS = slice(96, 104)
EYE_TERMS = slice(0, 104)
FACE_GRID_4X4 = slice(104, 120)
HEAD_TERMS = slice(104, 128)


class Featurizer(ABC):
    """Maps the inputs of one frame to a (128,) float32 vector."""

    name: ClassVar[str]
    dim: int = FEATURE_DIM
    needs_color: ClassVar[bool] = False
    """Whether the pipeline must decode the frame in colour for this featurizer."""

    @abstractmethod
    def __call__(self, inputs: GazeInputs) -> np.ndarray:
        """(128,) float32 features of one frame."""


@dataclass
class AppearanceConfig:
    """Settings of the weight-free appearance featurizer."""

    eye_box: tuple[float, float] = (0.30, 0.17)
    """Eye patch size (width, height) in face widths: the eye opening plus a margin, not the
    brow."""
    patch_px: tuple[int, int] = (32, 18)
    """Patch resolution (width, height); must be 8 x 4 by 6 x 3 divisible for the 6 x 8 grid."""
    pupil_threshold: float = 0.7
    """Darkness above which a pixel counts toward the pupil centroid (after equalisation
    ~30% of the patch is above 0.7: iris, pupil, lashes)."""
    blob_sigma: float = 2.0
    """Blur (patch px) before taking the darkest point: about an iris radius."""
    head_terms: bool = True
    """Fill indices 104-127 with head position (iTracker feeds the face grid too). False
    zeroes them: a linear estimator calibrated at one head pose then cannot be thrown off by
    the face size/position terms when the person later leans in or out."""


class AppearanceFeaturizer(Featurizer):
    """Weight-free 128-D features: equalised eye patches, pupil position and head position."""

    name = "appearance"
    needs_color = False

    def __init__(self, config: AppearanceConfig | None = None, **overrides):
        self.config = config or AppearanceConfig(**overrides)
        w, h = self.config.patch_px
        if w % 8 or h % 6:
            raise ValueError(f"patch_px {self.config.patch_px} must be divisible into a 6 x 8 grid")
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        self._xs, self._ys = xs, ys

    def _eye_terms(self, patch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        w, h = cfg.patch_px
        eq = cv2.equalizeHist(patch)
        dark = 1.0 - eq.astype(np.float32) * (1.0 / 255.0)
        grid = dark.reshape(6, h // 6, 8, w // 8).mean(axis=(1, 3)).ravel()
        weight = np.maximum(dark - cfg.pupil_threshold, 0.0) ** 2
        total = float(weight.sum())
        if total > 1e-6:
            cx = float((weight * self._xs).sum()) / total
            cy = float((weight * self._ys).sum()) / total
        else:
            cx, cy = (w - 1) / 2, (h - 1) / 2
        blurred = cv2.GaussianBlur(dark, (0, 0), cfg.blob_sigma)
        bx, by, _ = subpixel_peak(blurred)
        pupil = np.array([cx / (w - 1), cy / (h - 1), bx / (w - 1), by / (h - 1)], dtype=np.float32)
        return grid.astype(np.float32), pupil

    def __call__(self, inputs: GazeInputs) -> np.ndarray:
        cfg = self.config
        out = np.empty(FEATURE_DIM, dtype=np.float32)
        pupils = []
        for i, grid_slice in ((0, LEFT_EYE_GRID), (1, RIGHT_EYE_GRID)):
            patch = inputs.eye_patch(i, cfg.patch_px, cfg.eye_box)
            grid, pupil = self._eye_terms(patch)
            out[grid_slice] = grid
            pupils.append(pupil)
        out[PUPIL_TERMS] = np.concatenate(pupils)
        out[HEAD_TERMS] = head_terms(inputs) if cfg.head_terms else 0.0
        return np.clip(out, 0.0, 1.0, out=out)


def face_grid_coverage(box, frame_size, cells: int = 4) -> np.ndarray:
    """(cells * cells,) fraction of each frame cell covered by the face box (row-major)."""
    width, height = frame_size
    x, y, w, h = box
    edges_x = np.linspace(0.0, width, cells + 1)
    edges_y = np.linspace(0.0, height, cells + 1)
    ox = np.clip(np.minimum(edges_x[1:], x + w) - np.maximum(edges_x[:-1], x), 0, None) / (
        width / cells
    )
    oy = np.clip(np.minimum(edges_y[1:], y + h) - np.maximum(edges_y[:-1], y), 0, None) / (
        height / cells
    )
    return np.outer(oy, ox).ravel().astype(np.float32)


def head_terms(inputs: GazeInputs) -> np.ndarray:
    """The 24 head-position numbers (indices 104-127 of the appearance layout)."""
    width, height = inputs.frame_size
    x, y, w, h = inputs.face_box
    (lx, ly), (rx, ry) = inputs.eyes
    # Subject's right eye is on the image left: the eye line runs from it to the left eye.
    tilt = 0.5 + np.arctan2(ly - ry, lx - rx) / np.pi
    dist = np.hypot(lx - rx, ly - ry) / w
    mid_u = ((lx + rx) / 2 - x) / w
    mid_v = ((ly + ry) / 2 - y) / w
    score = inputs.match_score
    extra = np.array(
        [(x + w / 2) / width, (y + h / 2) / height, w / width, tilt, dist, mid_u, mid_v, score],
        dtype=np.float32,
    )
    return np.concatenate([face_grid_coverage(inputs.face_box, (width, height)), extra])


def _make_itracker(**kw) -> Featurizer:
    from gaze.itracker import ITrackerFeaturizer  # imports torch: only when asked for

    return ITrackerFeaturizer(**kw)


FEATURIZERS: dict[str, Callable[..., Featurizer]] = {
    "appearance": AppearanceFeaturizer,
    "itracker": _make_itracker,
}


def make_featurizer(name: str = "appearance", **kw) -> Featurizer:
    """Build a featurizer by name ("appearance" | "itracker"); ``kw`` go to its constructor."""
    try:
        factory = FEATURIZERS[name]
    except KeyError:
        raise ValueError(
            f"unknown featurizer {name!r}; choose one of {sorted(FEATURIZERS)}"
        ) from None
    return factory(**kw)
