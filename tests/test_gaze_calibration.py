"""Calibration from labelled webcam frames fits the directional interface's GazeEstimator."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from gaze import GazePipeline, testing
from interface.directional import GazeEstimator, direction_of
from server.live.frame_calibration import (
    calibrate_features,
    calibrate_frames,
    direction_targets,
)


@pytest.fixture(autouse=True)
def _one_thread():
    cv2.setNumThreads(1)


def _frames(directions, rng, start_seed):
    out = []
    for i, d in enumerate(directions):
        target = direction_targets([d])[0]
        out.append(
            testing.jpeg(
                gaze=testing.image_gaze(target),
                dx=rng.normal(0, 2),
                dy=rng.normal(0, 2),
                scale=1 + rng.normal(0, 0.01),
                noise=3.0,
                seed=start_seed + i,
            )
        )
    return out


def test_calibrate_from_frames_then_decode_held_out_directions():
    rng = np.random.default_rng(0)
    pipe = GazePipeline()
    # Paper protocol: look right, up, left, bottom in turn, 20 webcam images each.
    calib_dirs = np.repeat(np.arange(4), 20)
    frames = _frames(calib_dirs, rng, 0)
    frames.insert(10, b"not a jpeg")  # a broken frame during calibration is dropped, not fatal
    frames.insert(30, testing.encode_jpeg(testing.blank_frame()))  # so is a frame without a face
    targets = direction_targets(np.insert(np.insert(calib_dirs, 10, 0), 30, 1))
    result = calibrate_frames(frames, targets, pipeline=pipe)
    assert isinstance(result.estimator, GazeEstimator)
    assert result.rejected == {"invalid_frame": 1, "no_face": 1}
    assert len(result.features) == 80 and result.frames_total == 82
    assert result.train_direction_accuracy == 1.0
    # The same participant pipeline then decodes fresh frames of each direction.
    test_dirs = rng.integers(0, 4, 40)
    feats = np.array([pipe.process(f).features for f in _frames(test_dirs, rng, 1000)])
    acc = float((direction_of(result.estimator.predict(feats)) == test_dirs).mean())
    assert acc >= 0.9, acc
    # Stored as JSON and loaded back, it predicts the same.
    restored = GazeEstimator.from_dict(json.loads(json.dumps(result.estimator.to_dict())))
    np.testing.assert_allclose(restored.predict(feats), result.estimator.predict(feats))
    json.dumps(result.to_dict())


def test_calibrate_features_and_errors():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 128))
    y = direction_targets(np.repeat(np.arange(4), 10))
    x[:, 0] += 3 * y[:, 0]
    x[:, 1] += 3 * y[:, 1]
    r = calibrate_features(x, y)
    assert r.train_direction_accuracy > 0.9 and r.train_rmse < 1.0
    with pytest.raises(ValueError, match="at least 2 different"):
        calibrate_features(x, np.ones((40, 2)))
    with pytest.raises(ValueError, match="directions must be"):
        direction_targets([0, 7])
    with pytest.raises(ValueError, match="no usable calibration frame"):
        calibrate_frames([b"", b"x"], direction_targets([0, 1]))
    with pytest.raises(ValueError, match="frames but"):
        calibrate_frames([testing.jpeg()], direction_targets([0, 1]))


@pytest.mark.parametrize("change", ["darker", "closer", "farther", "moved"])
def test_eye_terms_still_decode_after_lighting_or_head_changes(change):
    # Calibrate at one pose and light, then keep going with the same pipeline after the light
    # dims or the person drifts closer/farther/sideways. The eye-in-head terms (0-103) are
    # normalised by the face size and histogram-equalised, so they still decode.
    from gaze.featurizers import EYE_TERMS

    rng = np.random.default_rng(5)
    pipe = GazePipeline()
    calib_dirs = np.repeat(np.arange(4), 20)
    feats = np.array([pipe.process(f).features for f in _frames(calib_dirs, rng, 0)])
    est = calibrate_features(feats[:, EYE_TERMS], direction_targets(calib_dirs)).estimator
    end = {
        "darker": dict(gain=0.55),
        "closer": dict(scale=1.2),
        "farther": dict(scale=0.85),
        "moved": dict(dx=100.0, dy=-40.0),
    }[change]
    drift, test = 20, 40
    correct = []
    for i in range(drift + test):
        t = min(1.0, i / drift)
        d = int(rng.integers(4))
        frame = testing.face_frame(
            gaze=testing.image_gaze(direction_targets([d])[0]),
            dx=t * end.get("dx", 0.0) + rng.normal(0, 2),
            dy=t * end.get("dy", 0.0) + rng.normal(0, 2),
            scale=1 + t * (end.get("scale", 1.0) - 1),
            noise=3.0,
            seed=500 + i,
        )
        gain = 1 + t * (end.get("gain", 1.0) - 1)
        frame = np.clip(frame.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        r = pipe.process(testing.encode_jpeg(frame))
        assert r.ok
        if i >= drift:
            correct.append(direction_of(est.predict(r.features[EYE_TERMS][None]))[0] == d)
    assert np.mean(correct) >= 0.9, np.mean(correct)
