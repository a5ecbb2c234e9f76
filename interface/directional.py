"""The default, non-adaptive directional interface (the paper's baseline).

Calibration (paper, "Baseline: directional interface"): the user looks at the
right, top, left and bottom of the screen in turn; we record N command signals
per target (10 in simulation, 20 with people) and fit a 2-D gaze position
estimator on them (Krafka et al. fit an SVR; ridge regression on standardised
features is our choice: closed form, JSON-serialisable, and as good on these
few samples). At run time the interface "moves toward the half of the screen
looked at": the dominant axis (and its sign) of the estimated gaze position
picks one of 4 directions, which each domain maps to one of its actions
(`DIRECTION_ACTIONS` in the domain module).

`GazeEstimator` is generic (features (N, D) -> positions (N, 2)); the gaze/
calibration helper and the live server reuse it for real webcam features.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from interface.domains import DOMAINS
from interface.users.base import CALIBRATION_DIRECTIONS, domain_name


@dataclass
class GazeEstimator:
    """Ridge regression from standardised features to 2-D gaze positions."""

    alpha: float = 10.0
    """Ridge penalty on standardised features (larger = smoother map; 40 samples vs 128 dims)."""
    mean: np.ndarray | None = field(default=None, repr=False)
    """(D,) feature means seen at fit time."""
    scale: np.ndarray | None = field(default=None, repr=False)
    """(D,) feature std seen at fit time (1 where a feature was constant, e.g. a dead ReLU unit)."""
    coef: np.ndarray | None = field(default=None, repr=False)
    """(D, 2) weights on standardised features."""
    intercept: np.ndarray | None = field(default=None, repr=False)
    """(2,) output offset."""

    @property
    def fitted(self) -> bool:
        return self.coef is not None

    @property
    def dim(self) -> int:
        if self.coef is None:
            raise RuntimeError("GazeEstimator is not fitted")
        return int(self.coef.shape[0])

    def fit(self, features: np.ndarray, targets: np.ndarray) -> GazeEstimator:
        """Fit on labelled samples: features (N, D), targets (N, 2) gaze positions."""
        x = np.asarray(features, dtype=np.float64)
        y = np.asarray(targets, dtype=np.float64)
        if x.ndim != 2 or y.ndim != 2 or y.shape[1] != 2 or len(x) != len(y):
            raise ValueError(
                f"need features (N, D) and targets (N, 2); got {x.shape} and {y.shape}"
            )
        if len(x) < 2:
            raise ValueError("need at least 2 calibration samples")
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            raise ValueError("calibration features/targets contain NaN or inf")
        if self.alpha <= 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        self.mean = x.mean(axis=0)
        std = x.std(axis=0)
        self.scale = np.where(std > 1e-8, std, 1.0)
        z = (x - self.mean) / self.scale
        self.intercept = y.mean(axis=0)
        yc = y - self.intercept
        n, d = z.shape
        if n < d:  # dual form: (Z Z^T + a I)^-1 is n x n
            self.coef = z.T @ np.linalg.solve(z @ z.T + self.alpha * np.eye(n), yc)
        else:
            self.coef = np.linalg.solve(z.T @ z + self.alpha * np.eye(d), z.T @ yc)
        return self

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N, D) features -> (N, 2) estimated gaze positions."""
        if self.coef is None:
            raise RuntimeError("GazeEstimator is not fitted; call fit() first")
        x = np.asarray(features, dtype=np.float64)
        if x.ndim == 1:
            x = x[None]
        if x.shape[-1] != self.coef.shape[0]:
            raise ValueError(f"expected features with {self.coef.shape[0]} dims, got {x.shape}")
        return ((x - self.mean) / self.scale) @ self.coef + self.intercept

    def to_dict(self) -> dict[str, Any]:
        """JSON-able parameters (lists of floats)."""
        if self.coef is None:
            raise RuntimeError("cannot serialise an unfitted GazeEstimator")
        return {
            "kind": "ridge",
            "alpha": float(self.alpha),
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "coef": self.coef.tolist(),
            "intercept": self.intercept.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GazeEstimator:
        try:
            if d.get("kind", "ridge") != "ridge":
                raise ValueError(f"unknown estimator kind {d.get('kind')!r}")
            est = cls(alpha=float(d["alpha"]))
            est.mean = np.asarray(d["mean"], dtype=np.float64)
            est.scale = np.asarray(d["scale"], dtype=np.float64)
            est.coef = np.asarray(d["coef"], dtype=np.float64)
            est.intercept = np.asarray(d["intercept"], dtype=np.float64)
        except KeyError as e:
            raise ValueError(f"GazeEstimator dict lacks field {e}") from e
        dim = est.coef.shape[0] if est.coef.ndim == 2 else -1
        if (
            est.coef.shape != (dim, 2)
            or est.mean.shape != (dim,)
            or est.scale.shape != (dim,)
            or est.intercept.shape != (2,)
        ):
            raise ValueError("GazeEstimator dict has inconsistent shapes")
        return est


def direction_of(positions: np.ndarray) -> np.ndarray:
    """(N, 2) gaze positions -> (N,) screen half looked at: 0 right, 1 up, 2 left, 3 down.

    Dominant axis with its sign, i.e. the calibration direction with the largest dot product.
    """
    return np.argmax(np.asarray(positions) @ CALIBRATION_DIRECTIONS.T, axis=1).astype(np.int64)


def direction_actions(domain: str) -> np.ndarray:
    """(4,) the domain action for looking right, up, left, down."""
    module = importlib.import_module(DOMAINS[domain_name(domain)][0])
    return np.asarray(module.DIRECTION_ACTIONS, dtype=np.int64)


def calibrate_estimator(
    user: Any,
    rng: np.random.Generator,
    samples_per_direction: int = 10,
    alpha: float = GazeEstimator.alpha,
) -> GazeEstimator:
    """Ask `user` to look at each of the 4 targets and fit a GazeEstimator on the samples."""
    if samples_per_direction < 1:
        raise ValueError("samples_per_direction must be >= 1")
    feats, targets = [], []
    for d in range(len(CALIBRATION_DIRECTIONS)):
        x = user.calibration_commands(d, samples_per_direction, rng)
        feats.append(x)
        targets.append(np.repeat(CALIBRATION_DIRECTIONS[d][None], len(x), axis=0))
    return GazeEstimator(alpha=alpha).fit(np.concatenate(feats), np.concatenate(targets))


class DirectionalInterface:
    """Commands -> estimated gaze position -> screen half -> domain action (stateless)."""

    kind = "directional"
    version = "1"

    def __init__(self, domain: str, estimator: GazeEstimator) -> None:
        if not estimator.fitted:
            raise ValueError("DirectionalInterface needs a fitted GazeEstimator")
        self.domain = domain_name(domain)
        self.estimator = estimator
        self.actions = direction_actions(self.domain)

    @classmethod
    def calibrate(
        cls,
        domain: str,
        user: Any,
        rng: np.random.Generator,
        samples_per_direction: int = 10,
        alpha: float = GazeEstimator.alpha,
    ) -> DirectionalInterface:
        """Calibrate on `user` (10 samples per direction in simulation, 20 with people)."""
        return cls(domain, calibrate_estimator(user, rng, samples_per_direction, alpha))

    def reset(self, n: int) -> None:
        """No per-episode history: the directional interface is memoryless."""

    def act(self, states: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """(n, sd) states (unused), (n, D) commands -> (n,) int64 actions."""
        return self.actions[direction_of(self.estimator.predict(commands))]

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "version": self.version,
            "domain": self.domain,
            "estimator": self.estimator.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DirectionalInterface:
        if d.get("kind") != cls.kind:
            raise ValueError(f"not a directional interface: kind={d.get('kind')!r}")
        return cls(d["domain"], GazeEstimator.from_dict(d["estimator"]))
