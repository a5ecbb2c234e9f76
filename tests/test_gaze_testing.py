"""gaze.testing: the real-photo webcam frames other parts' tests rely on."""

from __future__ import annotations

import cv2
import numpy as np

from gaze import testing


def _iris_x(frame: np.ndarray, eye_x: float, eye_y: float) -> float:
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(float)
    x0, y0 = int(eye_x) - 20, int(eye_y) - 8
    patch = grey[y0 : y0 + 16, x0 : x0 + 40]
    w = np.maximum(90 - patch, 0)  # iris/pupil pixels
    return x0 + float((w.sum(0) * np.arange(40)).sum() / w.sum())


def test_frames_shape_determinism_and_jpeg():
    f = testing.face_frame(dx=10, noise=3.0, seed=7)
    assert f.shape == (480, 640, 3) and f.dtype == np.uint8
    np.testing.assert_array_equal(f, testing.face_frame(dx=10, noise=3.0, seed=7))
    assert not np.array_equal(f, testing.face_frame(dx=10, noise=3.0, seed=8))
    data = testing.jpeg(dx=10)
    assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (480, 640, 3)
    assert testing.face_frame(size=(320, 240)).shape == (240, 320, 3)


def test_gaze_moves_both_irises_the_asked_way():
    k = testing.FACE_WIDTH_PX / 97.0
    eyes = [(320 + k * (x - 225.5), 240 + k * (y - 114.5)) for x, y in ((203, 100), (247, 102))]
    centre, right, left = (testing.face_frame(gaze=(g, 0)) for g in (0.0, 1.0, -1.0))
    for ex, ey in eyes:
        c = _iris_x(centre, ex, ey)
        assert _iris_x(right, ex, ey) > c + 1.5  # iris moves ~5 px; the dark centroid less (lashes)
        assert _iris_x(left, ex, ey) < c - 1.5
    # image_gaze: looking to one's own right moves the irises to the image's left.
    assert testing.image_gaze((1, 0)) == (-0.8, -0.0)
    assert testing.image_gaze((0, 1), magnitude=1.0) == (-0.0, -1.0)
