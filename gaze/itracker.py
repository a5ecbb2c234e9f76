"""iTracker (Krafka et al. 2016, "Eye Tracking for Everyone") in torch, as a featurizer.

The ORBIT user study (and X2T before it) used as x_t the 128 units of iTracker's joint
fully connected layer after its ReLU: the last hidden layer, just before the 2-D gaze
output. :class:`ITrackerModel` is the GazeCapture PyTorch architecture, layer for layer
(so its ``state_dict`` keys match GazeCapture's ``checkpoint.pth.tar``):

* eye tower (shared by both eyes) and face tower: conv 11x11/4 (96) - maxpool 3/2 -
  LRN(5) - conv 5x5 (256, groups 2) - maxpool 3/2 - LRN(5) - conv 3x3 (384) - conv 1x1 (64),
  ReLUs after each conv, on 224x224 RGB: 64 x 12 x 12 out;
* eyes: concat of both eye towers -> FC 128 + ReLU; face: FC 128 + ReLU -> FC 64 + ReLU;
  face grid (25x25): FC 256 + ReLU -> FC 128 + ReLU;
* joint: concat (128 + 64 + 128) -> FC 128 + ReLU  (**the feature**) -> FC 2 (gaze, cm).

GazeCapture weights are research-licensed and not shipped: the user supplies a
checkpoint path. Input normalisation follows X2T's ``face_processor.py``: RGB crops in
0..255 minus the GazeCapture mean images (``mean_face_224.mat`` etc., 0..255), divided
by 255. The means are read from the checkpoint (keys ``mean_face``, ``mean_left``,
``mean_right``) or from a folder holding the three ``.mat`` files; without them a flat
mid-grey mean (127.5) is used and a warning is logged (fine for random weights, not for
GazeCapture weights).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

from gaze.featurizers import FEATURE_DIM, Featurizer
from gaze.inputs import CROP_SIZE, GRID_SIZE, GazeInputs

log = logging.getLogger(__name__)

MEAN_FILES = {
    "face": "mean_face_224.mat",
    "left": "mean_left_224.mat",
    "right": "mean_right_224.mat",
}


class ItrackerImageModel(nn.Module):
    """Conv tower shared by both eyes (one instance) and used by the face (another instance)."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 96, kernel_size=11, stride=4, padding=0),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.CrossMapLRN2d(size=5, alpha=0.0001, beta=0.75, k=1.0),
            nn.Conv2d(96, 256, kernel_size=5, stride=1, padding=2, groups=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.CrossMapLRN2d(size=5, alpha=0.0001, beta=0.75, k=1.0),
            nn.Conv2d(256, 384, kernel_size=3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(384, 64, kernel_size=1, stride=1, padding=0),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x).flatten(1)


class FaceImageModel(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = ItrackerImageModel()
        self.fc = nn.Sequential(
            nn.Linear(12 * 12 * 64, 128),
            nn.ReLU(inplace=True),
            nn.Linear(128, 64),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.conv(x))


class FaceGridModel(nn.Module):
    def __init__(self, grid_size: int = GRID_SIZE) -> None:
        super().__init__()
        self.fc = nn.Sequential(
            nn.Linear(grid_size * grid_size, 256),
            nn.ReLU(inplace=True),
            nn.Linear(256, 128),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(x.flatten(1))


class ITrackerModel(nn.Module):
    """iTracker; ``features(...)`` is the 128-D joint FC + ReLU output, ``forward`` the 2-D gaze."""

    def __init__(self) -> None:
        super().__init__()
        self.eyeModel = ItrackerImageModel()
        self.faceModel = FaceImageModel()
        self.gridModel = FaceGridModel()
        self.eyesFC = nn.Sequential(nn.Linear(2 * 12 * 12 * 64, 128), nn.ReLU(inplace=True))
        self.fc = nn.Sequential(
            nn.Linear(128 + 64 + 128, 128), nn.ReLU(inplace=True), nn.Linear(128, 2)
        )

    def features(
        self,
        faces: torch.Tensor,
        eyes_left: torch.Tensor,
        eyes_right: torch.Tensor,
        face_grids: torch.Tensor,
    ) -> torch.Tensor:
        x_eyes = self.eyesFC(torch.cat((self.eyeModel(eyes_left), self.eyeModel(eyes_right)), 1))
        x = torch.cat((x_eyes, self.faceModel(faces), self.gridModel(face_grids)), 1)
        return self.fc[1](self.fc[0](x))

    def forward(
        self,
        faces: torch.Tensor,
        eyes_left: torch.Tensor,
        eyes_right: torch.Tensor,
        face_grids: torch.Tensor,
    ) -> torch.Tensor:
        return self.fc[2](self.features(faces, eyes_left, eyes_right, face_grids))


def save_checkpoint(
    model: ITrackerModel, path: str | Path, means: dict[str, np.ndarray] | None = None
) -> None:
    """Write a GazeCapture-style checkpoint ({'state_dict', 'epoch', 'best_prec1'}) [+ means]."""
    payload: dict = {"state_dict": model.state_dict(), "epoch": 0, "best_prec1": float("nan")}
    for key, img in (means or {}).items():
        payload[f"mean_{key}"] = torch.as_tensor(np.asarray(img, dtype=np.float32))
    torch.save(payload, str(path))


def load_checkpoint(path: str | Path) -> tuple[ITrackerModel, dict[str, np.ndarray]]:
    """Load an iTracker checkpoint (GazeCapture's ``checkpoint.pth.tar`` layout, a bare state
    dict, or one saved by :func:`save_checkpoint`). Raises FileNotFoundError / ValueError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"iTracker checkpoint not found: {path}. GazeCapture weights are research-licensed and "
            "not shipped with this project; obtain checkpoint.pth.tar from the GazeCapture project "
            "(gazecapture.csail.mit.edu) and pass its path."
        )
    try:
        # weights_only: a checkpoint is data, never code to run.
        payload = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a bad file
        raise ValueError(
            f"not a readable torch checkpoint: {path} ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(payload, dict):
        raise ValueError(f"checkpoint {path} holds a {type(payload).__name__}, not a dict")
    state = payload.get("state_dict", payload)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"checkpoint {path} has no tensor state_dict")
    state = {k.removeprefix("module."): v for k, v in state.items()}  # nn.DataParallel prefix
    model = ITrackerModel()
    missing, unexpected = model.load_state_dict(state, strict=False)
    # X2T's variant drops the final 2-unit layer, which the feature does not use.
    missing = [k for k in missing if not k.startswith("fc.2.")]
    if missing or unexpected:
        raise ValueError(
            f"checkpoint {path} does not match the iTracker architecture: "
            f"missing {missing[:6]}{'...' if len(missing) > 6 else ''}, "
            f"unexpected {unexpected[:6]}{'...' if len(unexpected) > 6 else ''}"
        )
    model.eval()
    means = {}
    for key in MEAN_FILES:
        if f"mean_{key}" in payload:
            means[key] = np.asarray(payload[f"mean_{key}"], dtype=np.float32)
    return model, means


def load_mean_images(folder: str | Path) -> dict[str, np.ndarray]:
    """GazeCapture's mean images (``image_mean``, 224x224x3, 0..255) from their .mat files."""
    from scipy.io import loadmat

    folder = Path(folder)
    means = {}
    for key, name in MEAN_FILES.items():
        file = folder / name
        if not file.is_file():
            raise FileNotFoundError(f"iTracker mean image not found: {file}")
        means[key] = np.asarray(loadmat(str(file))["image_mean"], dtype=np.float32)
    return means


class ITrackerFeaturizer(Featurizer):
    """iTracker's 128-D joint-layer features of one frame.

    Args:
        checkpoint: path to an iTracker checkpoint (required unless ``model`` is given).
        model: an already built model (e.g. seeded random weights in tests).
        means_dir: folder with GazeCapture's ``mean_*_224.mat`` (overrides means in the checkpoint).
        num_threads: if given, ``torch.set_num_threads`` (process-wide) at construction.
    """

    name = "itracker"
    needs_color = True

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        *,
        model: ITrackerModel | None = None,
        means_dir: str | Path | None = None,
        num_threads: int | None = None,
    ):
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        means: dict[str, np.ndarray] = {}
        if model is None:
            if checkpoint is None:
                raise ValueError(
                    "the itracker featurizer needs checkpoint=PATH (weights are not shipped)"
                )
            model, means = load_checkpoint(checkpoint)
        if means_dir is not None:
            means = load_mean_images(means_dir)
        if len(means) < len(MEAN_FILES):
            log.warning("iTracker mean images not given; subtracting a flat 127.5 instead")
        self.model = model.eval()
        self._means = {}
        for key in MEAN_FILES:
            img = means.get(key, np.full((CROP_SIZE, CROP_SIZE, 3), 127.5, dtype=np.float32))
            if img.shape != (CROP_SIZE, CROP_SIZE, 3):
                raise ValueError(
                    f"mean image {key} must be {CROP_SIZE}x{CROP_SIZE}x3, got {img.shape}"
                )
            self._means[key] = img.astype(np.float32)

    def _tensor(self, rgb: np.ndarray, key: str) -> torch.Tensor:
        x = (rgb.astype(np.float32) - self._means[key]) * (1.0 / 255.0)
        return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]

    def __call__(self, inputs: GazeInputs) -> np.ndarray:
        face = self._tensor(inputs.face_crop(), "face")
        left = self._tensor(inputs.eye_crop(0), "left")
        right = self._tensor(inputs.eye_crop(1), "right")
        grid = torch.from_numpy(inputs.face_grid().reshape(1, -1))
        with torch.inference_mode():
            out = self.model.features(face, left, right, grid)
        feats = out[0].numpy().astype(np.float32)
        assert feats.shape == (FEATURE_DIM,)
        return feats
