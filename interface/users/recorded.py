"""Recorded-gaze users: a real person's recorded 128-D webcam features, replayed.

Two sources, one replay (`ReplayedGazeUser`, built from a `GazeRecording` of arrays):

- `RecordedGazeUser`: the X2T gaze study, shipped with the package in
  interface/users/data/x2t-gaze/<session>/<participant>/ (MIT, see the LICENSE and
  README there). `ORBIT_GAZE_DATA` or `root=` point at another folder in the same layout,
  e.g. a lab's own recordings; participants are whichever integer-named folders hold
  both files:
  - data.hdf5: obses (T, 10, 128) = for each recorded step, 10 consecutive samples
    100 ms apart while the person looked at target k = targets[t] (k at angle
    2*pi*k/8, y up).
  - calibration_data.hdf5: signals (160, 128) with gaze_labels (160, 2) in pixels
    (y up, radius 300): 20 samples at each of the 8 targets.
- A participant of a study in the episode store: studies/store/replay.py reads their
  calibration samples and episodes and hands them to `recording_from_episodes`.

Per step the user maps its intended 2-D velocity (the same domain intent as the
simulated user) to the nearest of the 8 targets and emits that person's
recorded features for it. To keep the real temporal structure of gaze, an
episode plays one recorded group of consecutive samples in order, and draws a
new group (uniformly among that target's groups) when the group runs out or the
intended target changes. Optional extra lag (repeat the previous command with
probability lag_prob) defaults to 0: the recording already carries the person's
own noise. Calibration samples come from a separate recording (X2T's
calibration_data.hdf5, the store's calibration rows), so evaluation never reuses
calibration samples.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interface.centering import center_of
from interface.dataset import Episode
from interface.users.base import User, check_direction, domain_name
from interface.users.intent import intended_velocity

N_TARGETS = 8
SESSIONS = ("default", "offline")
PACKAGE_GAZE_ROOT = Path(__file__).resolve().parent / "data" / "x2t-gaze"
"""The X2T recordings shipped inside the package (found after `pip install` or `-e .`)."""
DEFAULT_GAZE_ROOT = Path(os.environ.get("ORBIT_GAZE_DATA") or PACKAGE_GAZE_ROOT)
"""Where recorded-gaze users are read from: env ORBIT_GAZE_DATA, else PACKAGE_GAZE_ROOT."""
GROUP_LEN = 10
"""Samples per replayed group (X2T's 10 consecutive samples; store runs are cut to this)."""


class GazeDataMissing(FileNotFoundError):
    """The recorded gaze files are not where we were told to look."""


def nearest_target(vectors: np.ndarray) -> np.ndarray:
    """(n, 2) directions (y up) -> (n,) nearest of the 8 targets k (angle 2*pi*k/8)."""
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 2)
    ang = np.arctan2(v[:, 1], v[:, 0])
    return (np.rint(ang / (2 * np.pi / N_TARGETS)).astype(np.int64)) % N_TARGETS


def list_participants(root: Path | str | None = None, session: str = "default") -> list[int]:
    """Participant ids recorded under root/session/: integer-named folders with both files."""
    if session not in SESSIONS:
        raise ValueError(f"session must be one of {SESSIONS}, got {session!r}")
    folder = Path(root if root is not None else DEFAULT_GAZE_ROOT) / session
    if not folder.is_dir():
        return []
    return sorted(
        int(p.name)
        for p in folder.iterdir()
        if p.name.isdigit()
        and (p / "data.hdf5").is_file()
        and (p / "calibration_data.hdf5").is_file()
    )


def load_participant(root: Path, participant: int, session: str) -> dict[str, np.ndarray]:
    """Read one participant's recordings into memory (a few MB) with a clear error if absent."""
    import h5py

    found = list_participants(root, session)
    if not found:
        raise GazeDataMissing(
            f"recorded gaze file not found: no participant folders with data.hdf5 and "
            f"calibration_data.hdf5 under {Path(root) / session}. Recordings are expected as "
            f"<root>/<default|offline>/<participant id>/ (set ORBIT_GAZE_DATA or pass root=...; "
            f"the package ships X2T's under {PACKAGE_GAZE_ROOT})."
        )
    if int(participant) not in found:
        raise ValueError(
            f"participant must be one of {found} (recorded under {Path(root) / session}), "
            f"got {participant!r}"
        )
    folder = Path(root) / session / str(int(participant))
    data_path, calib_path = folder / "data.hdf5", folder / "calibration_data.hdf5"
    with h5py.File(data_path, "r") as f:
        obses = np.asarray(f["obses"], dtype=np.float32)
        targets = np.asarray(f["targets"], dtype=np.int64)
    with h5py.File(calib_path, "r") as f:
        signals = np.asarray(f["signals"], dtype=np.float32)
        labels = np.asarray(f["gaze_labels"], dtype=np.float64)
    if obses.ndim != 3 or obses.shape[0] != len(targets):
        raise ValueError(f"{data_path}: obses {obses.shape} do not match targets {targets.shape}")
    return {"obses": obses, "targets": targets, "signals": signals, "labels": labels}


@dataclass(frozen=True)
class GazeRecording:
    """One person's recorded gaze, as arrays a `ReplayedGazeUser` plays back."""

    groups: np.ndarray
    """(G, L, D) float32: G groups of up to L consecutive samples (zero-padded)."""
    lengths: np.ndarray
    """(G,) int64: real samples in each group (1..L)."""
    targets: np.ndarray
    """(G,) int64: the target k (0..7, angle 2*pi*k/8, y up) intended during each group."""
    calibration: np.ndarray
    """(N, D) float32: calibration samples."""
    calibration_targets: np.ndarray
    """(N,) int64: the target k each calibration sample looked at."""
    source: dict[str, Any] = field(default_factory=dict)
    """JSON-able identity (goes into the user's describe())."""

    def __post_init__(self) -> None:
        g = len(self.groups)
        if self.groups.ndim != 3 or len(self.lengths) != g or len(self.targets) != g:
            raise ValueError(
                f"groups {self.groups.shape}, lengths {self.lengths.shape} and targets "
                f"{self.targets.shape} do not match"
            )
        if g == 0:
            raise ValueError(f"no recorded commands in {self.source or 'the recording'}")
        if np.any(self.lengths < 1) or np.any(self.lengths > self.groups.shape[1]):
            raise ValueError("every group needs 1..L samples")
        if len(self.calibration) != len(self.calibration_targets):
            raise ValueError("calibration samples and their targets differ in number")

    def calibration_center(self) -> np.ndarray:
        """(D,) the person's gaze centre: the mean of the per-target means of the calibration
        samples at the four cardinal targets (0, 2, 4, 6: the directions a live calibration
        shows), each target weighted equally."""
        return calibration_center(self.calibration, self.calibration_targets)

    def centered(self) -> GazeRecording:
        """The same recording with `calibration_center()` subtracted from every real sample
        (commands and calibration), so that features are relative to where this person's
        calibration put them (CENTERING says why)."""
        c = self.calibration_center()
        real = np.arange(self.groups.shape[1])[None, :] < self.lengths[:, None]
        groups = np.where(real[..., None], self.groups - c, 0.0).astype(np.float32)
        return dataclasses.replace(
            self,
            groups=groups,
            calibration=(self.calibration - c).astype(np.float32),
            source={**self.source, "centered": True},
        )


CENTERING = """Why a recorded person's features may be centred on their calibration (opt-in,
`center=True`): the 128-D features of two people, or of one person on two days, differ by a
large per-session offset (head position, lighting, camera). The project's ridge gaze decoder
fitted on seven X2T people's offline sessions puts 38.3 / 43.0 % of the eighth person's raw
samples nearest the right one of 8 targets (default / offline session, mean of the 8 people),
and 47.3 / 51.8 % once every session is centred on its own calibration centre
(scripts/gaze_centering_transfer.py, results/diagnostics/centering). A calibrated directional
interface is unchanged by a shift (its decoder centres its inputs); an interface pretrained on
other people is not."""


def calibration_center(calibration: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Mean of the per-target means of `calibration` over the cardinal targets 0, 2, 4, 6
    present (all present targets when none of them is)."""
    targets = np.asarray(targets)
    cardinal = np.isin(targets, (0, 2, 4, 6))
    keep = cardinal if cardinal.any() else np.ones(len(targets), bool)
    return center_of(np.asarray(calibration)[keep], targets[keep])


def recording_from_episodes(
    episodes: Sequence[Episode],
    calibration: np.ndarray,
    calibration_directions: np.ndarray,
    source: dict[str, Any] | None = None,
    group_len: int = GROUP_LEN,
) -> GazeRecording:
    """A recording from stored episodes: each command filed under the target it was meant for.

    The intended target of step t is the nearest of the 8 targets to the domain intent
    at s_t for the episode's goal (what a recorded or simulated user aimed at when it
    produced x_t; for a person, the project's model of what they aimed at). Runs of
    consecutive steps with one target become groups of at most `group_len` samples, so
    the replay keeps the person's temporal structure. calibration_directions: the
    stored 0..3 labels (right, up, left, down), filed as targets k = 0, 2, 4, 6.
    """
    chunks: list[np.ndarray] = []
    targets: list[int] = []
    for ep in episodes:
        if ep.length == 0:
            continue
        goals = np.full(ep.length, ep.goal, np.int64)
        k = nearest_target(intended_velocity(ep.domain, ep.states, goals))
        starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        ends = np.r_[starts[1:], ep.length]
        for a, b in zip(starts, ends, strict=True):
            for c in range(a, b, group_len):
                chunks.append(ep.commands[c : min(b, c + group_len)])
                targets.append(int(k[a]))
    dim = int(chunks[0].shape[1]) if chunks else int(np.asarray(calibration).shape[-1])
    groups = np.zeros((len(chunks), group_len, dim), np.float32)
    for i, c in enumerate(chunks):
        groups[i, : len(c)] = c
    directions = np.asarray(calibration_directions, np.int64).reshape(-1)
    if np.any((directions < 0) | (directions > 3)):
        raise ValueError("calibration directions must be 0..3 (right, up, left, down)")
    return GazeRecording(
        groups=groups,
        lengths=np.array([len(c) for c in chunks], np.int64),
        targets=np.array(targets, np.int64),
        calibration=np.asarray(calibration, np.float32).reshape(len(directions), -1),
        calibration_targets=2 * directions,
        source=dict(source or {}),
    )


def _nearest_present(present: np.ndarray) -> np.ndarray:
    """(8,) bool -> (8,) index of the nearest present target: itself when present, else the
    fewest steps round the circle (counter-clockwise first on a tie)."""
    have = np.flatnonzero(present)
    out = np.zeros(N_TARGETS, np.int64)
    for k in range(N_TARGETS):
        ccw = (have - k) % N_TARGETS
        cw = (k - have) % N_TARGETS
        key = 2 * np.minimum(ccw, cw) + (ccw > cw)
        out[k] = have[int(np.argmin(key))]
    return out


class ReplayedGazeUser(User):
    """Batched user whose commands are one person's recorded gaze features (a GazeRecording).

    A target that the recording never filed a command under (a short study may never
    have aimed down-left) borrows the nearest recorded target's groups."""

    def __init__(self, domain: Any, recording: GazeRecording, lag_prob: float = 0.0) -> None:
        super().__init__()
        self.domain = domain_name(domain)
        if not 0.0 <= lag_prob < 1.0:
            raise ValueError(f"lag_prob must lie in [0, 1), got {lag_prob}")
        self.lag_prob = float(lag_prob)
        self.recording = recording
        self.dim = int(recording.groups.shape[-1])
        self._obses = recording.groups  # (G, L, D)
        self._lengths = recording.lengths
        groups = [np.flatnonzero(recording.targets == k) for k in range(N_TARGETS)]
        fill = _nearest_present(np.array([len(g) > 0 for g in groups]))
        self._groups_of_target = [groups[fill[k]] for k in range(N_TARGETS)]
        self._calibration = [
            recording.calibration[recording.calibration_targets == k] for k in range(N_TARGETS)
        ]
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
        # Same random draws every step for every episode (stream independent of branching).
        u_group = rng.random(self.n)
        lag = rng.random(self.n) < self.lag_prob
        new = (k != self._target) | (self._group < 0) | (self._pos >= self._lengths[self._group])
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
            raise ValueError(f"{self.describe()} has no calibration samples for target {k}")
        # Without replacement while the recording lasts (X2T: 20 per target), then with.
        idx = (
            rng.permutation(len(pool))[: int(n)]
            if n <= len(pool)
            else rng.integers(0, len(pool), int(n))
        )
        return pool[idx].copy()

    def describe(self) -> dict[str, Any]:
        return {"kind": "recorded", **self.recording.source, "lag_prob": self.lag_prob}


class RecordedGazeUser(ReplayedGazeUser):
    """An X2T participant (or a lab's recording in the same layout) replayed from disk."""

    def __init__(
        self,
        domain: Any,
        participant: int,
        root: Path | str | None = None,
        session: str = "default",
        lag_prob: float = 0.0,
        center: bool = False,
    ) -> None:
        """center: replay features minus the session's calibration centre
        (`GazeRecording.centered`, CENTERING)."""
        self.participant = int(participant)
        self.session = session
        self.root = Path(root) if root is not None else DEFAULT_GAZE_ROOT
        data = load_participant(self.root, self.participant, session)
        obses = data["obses"]  # (T, 10, D): every X2T group is full
        recording = GazeRecording(
            groups=obses,
            lengths=np.full(len(obses), obses.shape[1], np.int64),
            targets=data["targets"],
            calibration=data["signals"],
            calibration_targets=nearest_target(data["labels"]),
            source={"participant": self.participant, "session": session},
        )
        missing = [k for k in range(N_TARGETS) if not np.any(recording.targets == k)]
        if missing:  # X2T recorded every target; a gap means the wrong files
            raise ValueError(
                f"participant {participant} ({session}) has no recordings for targets {missing}"
            )
        super().__init__(domain, recording.centered() if center else recording, lag_prob)
