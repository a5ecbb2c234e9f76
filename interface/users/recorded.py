"""A recorded-gaze user: a real person's recorded 128-D webcam features (X2T gaze study).

Data: /work/shared/data/x2t-gaze/<session>/<participant>/ (see its README):
- data.hdf5: obses (T, 10, 128) = for each recorded step, 10 consecutive samples
  100 ms apart while the person looked at target k = targets[t] (k at angle
  2*pi*k/8, y up).
- calibration_data.hdf5: signals (160, 128) with gaze_labels (160, 2) in pixels
  (y up, radius 300): 20 samples at each of the 8 targets.

Per step the user maps its intended 2-D velocity (the same domain intent as the
simulated user) to the nearest of the 8 targets and emits that person's
recorded features for it. To keep the real temporal structure of gaze, an
episode plays one recorded group of 10 consecutive samples in order, and draws a
new group (uniformly among that target's groups) when the group runs out or the
intended target changes. Optional extra lag (repeat the previous command with
probability lag_prob) defaults to 0: the recording already carries the person's
own noise. Calibration samples come from calibration_data.hdf5 (a separate
recording), so evaluation never reuses calibration samples.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from interface.users.base import User, check_direction, domain_name
from interface.users.intent import intended_velocity

N_TARGETS = 8
PARTICIPANTS = tuple(range(8))
SESSIONS = ("default", "offline")
DEFAULT_GAZE_ROOT = Path(
    os.environ.get(
        "ORBIT_GAZE_DATA", Path(__file__).resolve().parents[3] / "shared" / "data" / "x2t-gaze"
    )
)
"""Where the X2T recordings live (env ORBIT_GAZE_DATA overrides; default /work/shared/data/x2t-gaze)."""


class GazeDataMissing(FileNotFoundError):
    """The recorded gaze files are not where we were told to look."""


def nearest_target(vectors: np.ndarray) -> np.ndarray:
    """(n, 2) directions (y up) -> (n,) nearest of the 8 targets k (angle 2*pi*k/8)."""
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 2)
    ang = np.arctan2(v[:, 1], v[:, 0])
    return (np.rint(ang / (2 * np.pi / N_TARGETS)).astype(np.int64)) % N_TARGETS


def load_participant(root: Path, participant: int, session: str) -> dict[str, np.ndarray]:
    """Read one participant's recordings into memory (a few MB) with a clear error if absent."""
    import h5py

    if session not in SESSIONS:
        raise ValueError(f"session must be one of {SESSIONS}, got {session!r}")
    if int(participant) not in PARTICIPANTS:
        raise ValueError(f"participant must be one of {PARTICIPANTS}, got {participant!r}")
    folder = Path(root) / session / str(int(participant))
    data_path, calib_path = folder / "data.hdf5", folder / "calibration_data.hdf5"
    for path in (data_path, calib_path):
        if not path.is_file():
            raise GazeDataMissing(
                f"recorded gaze file not found: {path}. The X2T gaze recordings are expected under "
                f"{Path(root)}/<default|offline>/<0..7>/ (set ORBIT_GAZE_DATA or pass root=...)."
            )
    with h5py.File(data_path, "r") as f:
        obses = np.asarray(f["obses"], dtype=np.float32)
        targets = np.asarray(f["targets"], dtype=np.int64)
    with h5py.File(calib_path, "r") as f:
        signals = np.asarray(f["signals"], dtype=np.float32)
        labels = np.asarray(f["gaze_labels"], dtype=np.float64)
    if obses.ndim != 3 or obses.shape[0] != len(targets):
        raise ValueError(f"{data_path}: obses {obses.shape} do not match targets {targets.shape}")
    return {"obses": obses, "targets": targets, "signals": signals, "labels": labels}


class RecordedGazeUser(User):
    """Batched user whose commands are one real person's recorded gaze features."""

    def __init__(
        self,
        domain: Any,
        participant: int,
        root: Path | str | None = None,
        session: str = "default",
        lag_prob: float = 0.0,
    ) -> None:
        super().__init__()
        self.domain = domain_name(domain)
        self.participant = int(participant)
        self.session = session
        self.root = Path(root) if root is not None else DEFAULT_GAZE_ROOT
        if not 0.0 <= lag_prob < 1.0:
            raise ValueError(f"lag_prob must lie in [0, 1), got {lag_prob}")
        self.lag_prob = float(lag_prob)
        data = load_participant(self.root, self.participant, session)
        self.dim = int(data["obses"].shape[-1])
        self._obses = data["obses"]  # (T, G, D)
        self._groups_of_target = [np.flatnonzero(data["targets"] == k) for k in range(N_TARGETS)]
        missing = [k for k, g in enumerate(self._groups_of_target) if len(g) == 0]
        if missing:
            raise ValueError(
                f"participant {participant} ({session}) has no recordings for targets {missing}"
            )
        calib_k = nearest_target(data["labels"])
        self._calibration = [data["signals"][calib_k == k] for k in range(N_TARGETS)]
        self._group = np.zeros(0, np.int64)
        self._pos = np.zeros(0, np.int64)
        self._target = np.zeros(0, np.int64)
        self._prev: np.ndarray | None = None

    def _reset_state(self) -> None:
        self._group = np.full(self.n, -1, np.int64)
        self._pos = np.zeros(self.n, np.int64)
        self._target = np.full(self.n, -1, np.int64)
        self._prev = None

    def intended_target(self, states: np.ndarray) -> np.ndarray:
        return nearest_target(intended_velocity(self.domain, states, self.goals))

    def command(self, states: np.ndarray) -> np.ndarray:
        states = self._require_reset(states)
        rng = self._rng
        k = self.intended_target(states)
        group_len = self._obses.shape[1]
        # Same random draws every step for every episode (stream independent of branching).
        u_group = rng.random(self.n)
        lag = rng.random(self.n) < self.lag_prob
        new = (k != self._target) | (self._group < 0) | (self._pos >= group_len)
        for i in np.flatnonzero(new):
            pool = self._groups_of_target[k[i]]
            self._group[i] = pool[int(u_group[i] * len(pool))]
            self._pos[i] = 0
        self._target = k
        out = self._obses[self._group, self._pos].copy()
        self._pos += 1
        if self._prev is not None:
            out[lag] = self._prev[lag]
        self._prev = out
        return out.copy()

    def calibration_commands(self, direction: int, n: int, rng: np.random.Generator) -> np.ndarray:
        k = 2 * check_direction(direction)  # right, up, left, down = targets 0, 2, 4, 6
        pool = self._calibration[k]
        if len(pool) == 0:
            raise ValueError(
                f"participant {self.participant} has no calibration samples for target {k}"
            )
        # Without replacement while the recording lasts (20 per target), then with replacement.
        idx = (
            rng.permutation(len(pool))[: int(n)]
            if n <= len(pool)
            else rng.integers(0, len(pool), int(n))
        )
        return pool[idx].copy()

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "recorded",
            "participant": self.participant,
            "session": self.session,
            "lag_prob": self.lag_prob,
        }
