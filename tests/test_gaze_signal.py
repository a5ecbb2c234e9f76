"""The features carry gaze: frames in which only the irises move (local warp of the real photo)
are separated by a linear probe trained on some frames and tested on held-out ones."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gaze import GazePipeline, testing
from gaze.featurizers import EYE_TERMS, HEAD_TERMS

DIRECTIONS = np.array(
    [(1, 0), (0, -1), (-1, 0), (0, 1)], dtype=float
)  # right, up, left, down (image y down)


@pytest.fixture(autouse=True)
def _one_thread():
    cv2.setNumThreads(1)


def _session(
    n: int,
    seed: int,
    magnitude: float = 0.6,
    jitter_px: float = 2.0,
    jitter_scale: float = 0.01,
    continuous: bool = False,
    fresh: bool = False,
):
    """n webcam-like JPEG frames of a participant holding still (small head jitter, sensor noise)
    while looking in random directions; returns features, direction labels and gaze vectors."""
    rng = np.random.default_rng(seed)
    pipe = GazePipeline()
    feats, labels, gazes = [], [], []
    for i in range(n):
        label = int(rng.integers(4))
        gaze = rng.uniform(-1, 1, 2) if continuous else DIRECTIONS[label] * magnitude
        frame = testing.jpeg(
            dx=rng.normal(0, jitter_px),
            dy=rng.normal(0, jitter_px),
            scale=1 + rng.normal(0, jitter_scale),
            gaze=tuple(gaze),
            noise=3.0,
            seed=seed * 1000 + i,
            quality=85,
        )
        r = (GazePipeline() if fresh else pipe).process(frame)
        assert r.ok, r.reason
        feats.append(r.features)
        labels.append(label)
        gazes.append(gaze)
    return np.array(feats), np.array(labels), np.array(gazes)


def _ridge(train_x, train_y, test_x, alpha=1.0):
    mu, sd = train_x.mean(0), train_x.std(0) + 1e-6
    z = lambda x: np.hstack([(x - mu) / sd, np.ones((len(x), 1))])  # noqa: E731
    zt = z(train_x)
    w = np.linalg.solve(zt.T @ zt + alpha * np.eye(zt.shape[1]), zt.T @ train_y)
    return z(test_x) @ w


def _probe_accuracy(x, labels, n_train):
    scores = _ridge(x[:n_train], np.eye(4)[labels[:n_train]], x[n_train:])
    return float((scores.argmax(1) == labels[n_train:]).mean())


def test_only_the_eye_region_changes():
    base = testing.face_frame().astype(int)
    for gaze in [(1, 0), (-1, 0), (0, 1), (0, -1)]:
        diff = np.abs(testing.face_frame(gaze=gaze).astype(int) - base).max(axis=2)
        ys, xs = np.nonzero(diff > 2)
        assert len(xs) > 50  # the irises did move
        # All changed pixels lie in two small discs around the eyes (face is 160 px wide, the
        # eyes 0.27 face widths apart): the rest of the frame is identical.
        k = testing.FACE_WIDTH_PX / 97.0
        eyes = [(320 + k * (x - 225.5), 240 + k * (y - 114.5)) for x, y in ((203, 100), (247, 102))]
        dist = np.min([np.hypot(xs - ex, ys - ey) for ex, ey in eyes], axis=0)
        assert dist.max() < 0.2 * testing.FACE_WIDTH_PX


def test_linear_probe_separates_gaze_directions_on_held_out_frames():
    x, labels, _ = _session(160, seed=1)
    acc = _probe_accuracy(x, labels, n_train=80)
    assert acc >= 0.9, acc  # chance is 0.25
    # The signal is in the eye terms, not in the head/face-grid terms.
    assert _probe_accuracy(x[:, EYE_TERMS], labels, 80) >= 0.9
    assert _probe_accuracy(x[:, HEAD_TERMS], labels, 80) < 0.6


def test_probe_on_shuffled_labels_is_at_chance():
    # Control: the same probe cannot "separate" labels that carry no relation to the frames.
    x, labels, _ = _session(160, seed=2)
    shuffled = np.random.default_rng(0).permutation(labels)
    assert _probe_accuracy(x, shuffled, n_train=80) < 0.45


def test_continuous_gaze_is_linearly_decodable():
    x, _, gaze = _session(160, seed=3, continuous=True, jitter_px=3.0, jitter_scale=0.02)
    pred = _ridge(x[:80], gaze[:80], x[80:], alpha=3.0)
    r2 = 1 - ((pred - gaze[80:]) ** 2).sum(0) / ((gaze[80:] - gaze[80:].mean(0)) ** 2).sum(0)
    assert (r2 > 0.8).all(), r2


def test_single_frames_without_tracking_history_also_separate_left_from_right():
    x, labels, _ = _session(48, seed=4, fresh=True)
    lr = np.isin(labels, [0, 2])
    x, labels = x[lr], labels[lr]
    n = len(x) // 2
    score = _ridge(x[:n], (labels[:n] == 0).astype(float)[:, None], x[n:])[:, 0]
    acc = float(((score > 0.5) == (labels[n:] == 0)).mean())
    assert acc >= 0.85, acc
