"""The iTracker featurizer: architecture/shapes, determinism, checkpoint loading and its errors.
GazeCapture weights are not shipped, so the network runs with seeded random weights here."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from gaze import GazePipeline, make_featurizer, testing
from gaze.itracker import ITrackerFeaturizer, ITrackerModel, load_checkpoint, save_checkpoint


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def model() -> ITrackerModel:
    torch.manual_seed(0)
    return ITrackerModel().eval()


@pytest.fixture(scope="module")
def checkpoint(model, tmp_path_factory):
    # GazeCapture's layout: {'state_dict' (nn.DataParallel 'module.' keys), 'epoch', 'best_prec1'}.
    path = tmp_path_factory.mktemp("itracker") / "checkpoint.pth.tar"
    state = {f"module.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, "epoch": 25, "best_prec1": 1.86}, str(path))
    return path


def test_architecture_shapes(model):
    x = torch.zeros(2, 3, 224, 224)
    assert model.eyeModel(x).shape == (2, 64 * 12 * 12)
    grid = torch.zeros(2, 625)
    feats = model.features(x, x, x, grid)
    assert feats.shape == (2, 128)
    assert model(x, x, x, grid).shape == (2, 2)
    # The state-dict keys are GazeCapture's (so its checkpoint.pth.tar loads).
    keys = set(model.state_dict())
    assert {
        "eyeModel.features.0.weight",
        "faceModel.fc.2.weight",
        "gridModel.fc.0.weight",
        "eyesFC.0.weight",
        "fc.0.weight",
        "fc.2.weight",
    } <= keys


def test_features_on_a_face_frame_are_relu_and_deterministic(checkpoint):
    frame = testing.jpeg(dx=-30, dy=15, noise=2.0)
    a = GazePipeline(featurizer="itracker", checkpoint=str(checkpoint)).process(frame)
    b = GazePipeline(featurizer=make_featurizer("itracker", checkpoint=str(checkpoint))).process(
        frame
    )
    assert a.ok and b.ok
    assert a.features.shape == (128,) and a.features.dtype == np.float32
    assert (a.features >= 0).all() and (a.features > 0).any()  # a ReLU output, not all dead
    np.testing.assert_array_equal(a.features, b.features)


def test_features_respond_to_the_eyes_and_to_the_face_position(model):
    feat = ITrackerFeaturizer(model=model)
    pipe = GazePipeline(featurizer=feat)
    f0 = pipe.process(testing.jpeg(gaze=(0, 0))).features
    f1 = pipe.process(testing.jpeg(gaze=(1, 0))).features
    moved = GazePipeline(featurizer=feat).process(testing.jpeg(dx=150)).features
    assert np.abs(f1 - f0).sum() > 0  # only the irises moved
    assert np.abs(moved - f0).sum() > np.abs(f1 - f0).sum()


def test_round_trip_and_mean_images(model, tmp_path):
    means = {
        k: np.full((224, 224, 3), v, np.float32)
        for k, v in (("face", 120), ("left", 100), ("right", 90))
    }
    path = tmp_path / "own.pt"
    save_checkpoint(model, path, means=means)
    loaded, loaded_means = load_checkpoint(path)
    for (k, v), (_, w) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(v, w), k
    assert set(loaded_means) == {"face", "left", "right"} and loaded_means["left"][0, 0, 0] == 100
    # X2T's variant without the final 2-unit layer also loads (the feature does not need it).
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("fc.2.")}
    torch.save(state, str(tmp_path / "x2t.pt"))
    load_checkpoint(tmp_path / "x2t.pt")


def test_missing_checkpoint_says_weights_are_not_shipped(tmp_path):
    with pytest.raises(FileNotFoundError, match="not shipped"):
        make_featurizer("itracker", checkpoint=str(tmp_path / "nope.pth.tar"))


@pytest.mark.parametrize("content", [b"", b"this is not a torch file", b"PK\x03\x04garbage"])
def test_corrupt_checkpoint_is_a_clear_error(tmp_path, content):
    path = tmp_path / "bad.pth.tar"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="not a readable torch checkpoint"):
        ITrackerFeaturizer(checkpoint=path)


def test_wrong_architecture_is_a_clear_error(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"state_dict": {"conv.weight": torch.zeros(3, 3)}}, str(path))
    with pytest.raises(ValueError, match="does not match the iTracker architecture"):
        ITrackerFeaturizer(checkpoint=path)
    torch.save([1, 2, 3], str(path))
    with pytest.raises(ValueError, match="not a dict"):
        ITrackerFeaturizer(checkpoint=path)
