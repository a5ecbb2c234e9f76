"""Face/eye detection, tracking and the iTracker inputs on a real photograph (skimage astronaut),
shifted, scaled and re-encoded as JPEG like a webcam frame."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from gaze import FEATURE_DIM, GazePipeline, face_grid, make_featurizer, testing
from gaze.featurizers import FACE_GRID_4X4, HEAD_TERMS
from gaze.inputs import GazeInputs
from gaze.tracking import Pyramid

# True eye centres of the photo (source pixels) mapped into a face_frame: iris centres at gaze 0.
_SRC_EYES = ((247.0, 102.0), (203.0, 100.0))  # subject's left eye (image right), right eye


def true_eyes(dx=0.0, dy=0.0, scale=1.0):
    k = scale * testing.FACE_WIDTH_PX / 97.0
    return [(320 + dx + k * (x - 225.5), 240 + dy + k * (y - 114.5)) for x, y in _SRC_EYES]


@pytest.fixture(autouse=True)
def _one_thread():
    cv2.setNumThreads(1)


@pytest.mark.parametrize(
    "dx, dy, scale", [(0, 0, 1.0), (-150, 60, 0.9), (140, -70, 1.2), (60, 100, 0.75)]
)
def test_face_and_eyes_found_where_they_are(dx, dy, scale):
    r = GazePipeline().process(testing.jpeg(dx=dx, dy=dy, scale=scale, noise=2.0, quality=80))
    assert r.status == "ok", r.reason
    assert r.eyes_detected == 2
    x, y, w, h = r.face_box
    ex, ey, ew, _ = testing.face_box_expected(dx, dy, scale)
    assert abs((x + w / 2) - (ex + ew / 2)) < 0.08 * ew
    assert abs((y + h / 2) - (ey + ew / 2)) < 0.08 * ew
    assert 0.85 < w / ew < 1.2
    for found, true in zip(r.eyes, true_eyes(dx, dy, scale), strict=True):
        assert np.hypot(found[0] - true[0], found[1] - true[1]) < 0.06 * ew, (found, true)
    assert r.features.shape == (FEATURE_DIM,) and r.features.dtype == np.float32
    assert np.all(np.isfinite(r.features)) and r.features.min() >= 0.0 and r.features.max() <= 1.0
    assert set(r.timings) == {"decode", "detect", "featurize", "total"}
    json.dumps(r.to_dict())  # JSON-able for the server


def test_features_are_deterministic():
    frames = [
        testing.jpeg(dx=d, gaze=(g, 0), noise=3, seed=i)
        for i, (d, g) in enumerate([(0, 0), (5, 1), (8, -1)])
    ]
    a = [GazePipeline().process(f).features for f in frames]
    b = [GazePipeline().process(f).features for f in frames]
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    # And a tracked sequence replays identically.
    p1, p2 = GazePipeline(), GazePipeline()
    for f in frames:
        np.testing.assert_array_equal(p1.process(f).features, p2.process(f).features)


def test_face_grid_follows_the_face():
    # iTracker's 25x25 grid (GazeCapture faceGridFromFaceRect) and our 4x4 coverage version.
    frame_size = (640, 480)
    g = face_grid((160.0, 120.0, 320.0, 240.0), frame_size)
    assert g.shape == (25, 25) and g.sum() == pytest.approx(13 * 13)
    assert g[6:19, 6:19].all() and not g[:6].any() and not g[:, :6].any()
    # Faces sticking out of the frame are clipped, not wrapped.
    g = face_grid((-100.0, 400.0, 200.0, 200.0), frame_size)
    assert g[:, :4].any() and not g[:, 5:].any() and g[-1].any() and not g[:20].any()

    left = GazePipeline().process(testing.jpeg(dx=-170, dy=0))
    right = GazePipeline().process(testing.jpeg(dx=170, dy=0))
    up = GazePipeline().process(testing.jpeg(dx=0, dy=-110))
    for r in (left, right, up):
        assert r.ok
    cols = lambda r: r.features[FACE_GRID_4X4].reshape(4, 4).sum(axis=0)  # noqa: E731
    rows = lambda r: r.features[FACE_GRID_4X4].reshape(4, 4).sum(axis=1)  # noqa: E731
    assert cols(left)[0] > 0.5 and cols(left)[3] == 0
    assert cols(right)[3] > 0.5 and cols(right)[0] == 0
    assert rows(up)[0] > rows(up)[3]
    # Face-centre terms (120: x, 121: y) move the same way, by about the shift / frame size.
    assert right.features[120] - left.features[120] == pytest.approx(340 / 640, abs=0.03)
    assert left.features[121] - up.features[121] == pytest.approx(110 / 480, abs=0.03)


def test_itracker_inputs_shapes_and_content():
    bgr = testing.face_frame(dx=30, noise=2.0)
    pipe = GazePipeline()
    r = pipe.process(bgr)
    assert r.ok
    inputs = GazeInputs(
        gray=Pyramid(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)),
        bgr=bgr,
        face_box=r.face_box,
        eyes=r.eyes,
    )
    face = inputs.face_crop()
    left, right = inputs.eye_crop(0), inputs.eye_crop(1)
    assert face.shape == left.shape == right.shape == (224, 224, 3) and face.dtype == np.uint8
    # An eye crop is centred on the iris/pupil: its centre is darker than its border.
    for eye in (left, right):
        grey = cv2.cvtColor(eye, cv2.COLOR_RGB2GRAY).astype(float)
        assert grey[90:134, 90:134].mean() < grey.mean() - 10
    grid = inputs.face_grid()
    assert grid.shape == (25, 25) and 20 < grid.sum() < 120


def test_tracking_follows_a_moving_face_and_recovers_after_loss():
    pipe = GazePipeline()
    events = []
    for i in range(40):
        dx = -120 + 6 * i  # 6 px per frame: a slow head movement
        r = pipe.process(testing.jpeg(dx=dx, dy=10 * np.sin(i / 6), noise=2.0, seed=i))
        assert r.ok, (i, r.reason)
        ex, _, ew, _ = testing.face_box_expected(dx, 10 * np.sin(i / 6))
        assert abs(r.face_box[0] + r.face_box[2] / 2 - (ex + ew / 2)) < 0.08 * ew
        events.append(r.event)
    assert events[0] == "acquired" and events.count("acquired") == 1  # tracked, not re-detected
    assert "verified" in events
    # Face leaves (grey wall) -> no_face; it comes back elsewhere -> found again.
    gone = pipe.process(testing.encode_jpeg(testing.blank_frame(100)))
    assert gone.status == "no_face"
    back = pipe.process(testing.jpeg(dx=150, dy=-40))
    assert back.ok and back.event == "acquired"
    assert abs(back.face_box[0] + back.face_box[2] / 2 - 470) < 15


def test_sudden_jump_is_reacquired():
    pipe = GazePipeline()
    assert pipe.process(testing.jpeg(dx=-150)).ok
    r = pipe.process(testing.jpeg(dx=160, dy=50))  # teleport: the template search window misses
    assert r.ok and r.event == "acquired"
    assert abs(r.face_box[0] + r.face_box[2] / 2 - 480) < 15


def test_head_terms_do_not_depend_on_gaze_when_tracked():
    pipe = GazePipeline()
    feats = [pipe.process(testing.jpeg(gaze=(g, 0.0))).features for g in (0.0, 1.0, -1.0, 0.0)]
    for f in feats[1:]:
        np.testing.assert_allclose(f[HEAD_TERMS][:-1], feats[0][HEAD_TERMS][:-1], atol=0.01)


def test_make_featurizer_names():
    assert make_featurizer("appearance").name == "appearance"
    with pytest.raises(ValueError, match="unknown featurizer"):
        make_featurizer("nope")
    with pytest.raises(ValueError, match="checkpoint"):
        make_featurizer("itracker")


def test_eye_anchors_survive_a_lost_track_and_reset_forgets_them():
    pipe = GazePipeline()
    assert pipe.process(testing.jpeg(gaze=(-1, 0))).ok
    assert pipe.process(testing.encode_jpeg(testing.blank_frame())).status == "no_face"
    back = pipe.process(testing.jpeg(gaze=(1, 0), dx=30))
    assert back.ok and back.event == "acquired"
    # Averaged over both acquisitions (at opposite gazes), not re-learnt from the last one.
    assert pipe.tracker.anchor_samples == (2, 2)
    for found, true in zip(back.eyes, true_eyes(dx=30), strict=True):
        assert abs(found[0] - true[0]) < 4.0
    pipe.reset()
    assert pipe.tracker.anchor_samples == (0, 0) and not pipe.tracker.tracking


def test_pipelines_in_parallel_threads_match_sequential_results():
    from concurrent.futures import ThreadPoolExecutor

    sessions = [
        [testing.jpeg(dx=10 * s + i, gaze=(0.3 * s - 0.5, 0), noise=2.0, seed=i) for i in range(6)]
        for s in range(4)
    ]

    def run(frames):
        pipe = GazePipeline()
        return np.array([pipe.process(f).features for f in frames])

    expected = [run(frames) for frames in sessions]
    with ThreadPoolExecutor(max_workers=4) as pool:
        got = list(pool.map(run, sessions))
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(e, g)


@pytest.mark.parametrize("scene", ["coffee", "moon", "immunohistochemistry", "covered"])
def test_face_leaving_gives_no_face_at_once(scene):
    # The tracker must not keep "tracking" the background once the face is gone.
    pipe = GazePipeline()
    assert pipe.process(testing.jpeg()).ok
    if scene == "covered":
        img = testing.face_frame()
        cv2.rectangle(img, (220, 140), (420, 340), testing.BACKGROUND_BGR, -1)
    else:
        from skimage import data

        rgb = getattr(data, scene)()
        rgb = np.stack([rgb] * 3, -1) if rgb.ndim == 2 else rgb[:, :, :3]
        img = cv2.resize(np.ascontiguousarray(rgb[:, :, ::-1]), (640, 480))
    assert pipe.process(testing.encode_jpeg(img)).status == "no_face"


def test_tracker_follows_the_face_size_between_haar_checks():
    # Leaning toward the camera: +25% face size over 25 frames, fewer than one Haar check.
    pipe = GazePipeline()
    start = pipe.process(testing.jpeg(scale=1.0, noise=2.0)).face_box[2]
    for i in range(1, 26):
        r = pipe.process(testing.jpeg(scale=1.0 + 0.01 * i, noise=2.0, seed=i))
        assert r.ok and r.event == "tracked"
    assert r.face_box[2] / start == pytest.approx(1.25, rel=0.05)


def test_detection_on_many_real_faces_and_non_faces():
    # skimage's LFW subset: 100 real faces (different people) and 100 non-face patches, 25x25
    # grey, upscaled to a 200 px face in a webcam-sized frame. Every 2nd one keeps this quick.
    from skimage import data

    patches = data.lfw_subset()

    def found(patch):  # noqa: E306
        frame = np.full((480, 640), 105, np.uint8)
        frame[140:340, 220:420] = cv2.resize(
            (patch * 255).astype(np.uint8), (200, 200), interpolation=cv2.INTER_CUBIC
        )
        return (
            GazePipeline().process(testing.encode_jpeg(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))).ok
        )

    faces = [found(p) for p in patches[:100:2]]
    non_faces = [found(p) for p in patches[100::2]]
    assert np.mean(faces) >= 0.9, np.mean(faces)
    assert np.mean(non_faces) <= 0.04, np.mean(non_faces)


def test_head_terms_can_be_switched_off():
    frame = testing.jpeg(dx=50)
    with_head = GazePipeline().process(frame).features
    without = GazePipeline(featurizer="appearance", head_terms=False).process(frame).features
    assert (without[HEAD_TERMS] == 0).all() and with_head[HEAD_TERMS].any()
    np.testing.assert_array_equal(without[:104], with_head[:104])
