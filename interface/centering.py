"""Gaze commands relative to a calibration: the centre, centred episodes and datasets, and an
interface that centres what it is given.

Why (interface/users/recorded.py's CENTERING has the figures): the 128-D features of two people,
or of one person on two days, differ by a large per-session offset, which a calibrated
directional interface absorbs and an interface pretrained on other people does not. Centring
every command on the mean of its session's calibration samples removes that offset. It is
opt-in and travels with the checkpoint (``cfg.extra["centered_commands"]``): an interface
pretrained on centred commands must be given centred commands, recorded (``orbit recorded
--center``) or live (``server/live``: each episode on the participant's calibration in effect).

Stored commands stay raw everywhere; centring is applied on the way in.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from interface.dataset import Episode, TrajectoryDataset

CENTERED_KEY = "centered_commands"
"""The checkpoint config's `extra` key that says the interface acts on centred commands."""


TARGETS_KEY = "center_targets"
"""The checkpoint config's `extra` key listing the calibration targets (names of
interface.users.base.CALIBRATION_TARGETS) whose per-target means made its centres. A centre
over other targets is another point (the mean of left and right lies elsewhere than the mean
of all four), so a live study must calibrate on the same targets. Absent: not recorded (older
checkpoints, `orbit recorded --center`), and not checked."""


def is_centered(cfg: Any) -> bool:
    """Whether an OrbitConfig (a checkpoint's) was trained on centred commands."""
    return bool(getattr(cfg, "extra", {}).get(CENTERED_KEY))


def center_targets(cfg: Any) -> tuple[str, ...] | None:
    """The calibration targets a centred checkpoint's centres were taken over, if recorded."""
    names = getattr(cfg, "extra", {}).get(TARGETS_KEY)
    return None if names is None else tuple(sorted(names))


def target_names(labels: np.ndarray) -> tuple[str, ...]:
    """The sorted names of the calibration targets present in `labels` (target indices)."""
    from interface.users.base import CALIBRATION_TARGETS

    name_of = {i: name for name, i in CALIBRATION_TARGETS.items()}
    return tuple(sorted(name_of[int(k)] for k in np.unique(labels)))


def center_of(features: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(D,) float32: the mean of the per-label means of `features` (N, D), each label weighted
    equally, so that a target with more samples does not pull the centre towards it."""
    x, y = np.asarray(features, np.float64), np.asarray(labels)
    if x.ndim != 2 or y.shape != (len(x),):
        raise ValueError(f"need features (N, D) and labels (N,), got {x.shape} and {y.shape}")
    present = np.unique(y)
    if not len(present):
        raise ValueError("no calibration samples to centre on")
    return np.mean([x[y == k].mean(0) for k in present], axis=0).astype(np.float32)


def centered_episode(episode: Episode, center: np.ndarray) -> Episode:
    """The same episode with `center` subtracted from every command (meta marks it)."""
    c = np.asarray(center, np.float32)
    if c.shape != episode.commands.shape[1:]:
        raise ValueError(f"centre of shape {c.shape} for commands {episode.commands.shape}")
    return dataclasses.replace(
        episode,
        commands=(episode.commands - c).astype(np.float32),
        meta={**episode.meta, "centered": True},
    )


def centered_dataset(data: TrajectoryDataset, centers: np.ndarray) -> TrajectoryDataset:
    """The dataset with centers[i] (N, D) subtracted from episode i's real steps (padding stays
    zero)."""
    c = np.asarray(centers, np.float32)
    if c.shape != (data.n_episodes, data.command_dim):
        raise ValueError(
            f"need one centre per episode ({data.n_episodes}, {data.command_dim}), got {c.shape}"
        )
    commands = np.where(data.mask[..., None], data.commands - c[:, None, :], 0.0)
    return dataclasses.replace(
        data,
        commands=commands.astype(np.float32),
        meta=[{**m, "centered": True} for m in data.meta] if data.meta else data.meta,
    )


class CenteredInterface:
    """Wraps a batched interface (CONTRACTS): act() subtracts `center` from the commands before
    the wrapped interface sees them. Everything else (reset, kind, version, weight swaps, the
    sampling generator) is the wrapped interface's."""

    def __init__(self, inner: Any, center: np.ndarray) -> None:
        self.inner = inner
        self.center = np.asarray(center, np.float32)

    def act(self, states: np.ndarray, commands: np.ndarray) -> np.ndarray:
        x = np.asarray(commands, np.float32)
        if x.shape[-1] != self.center.shape[-1]:
            raise ValueError(f"commands of dim {x.shape[-1]}, centre of dim {self.center.shape}")
        return self.inner.act(states, x - self.center)

    def __getattr__(self, name: str) -> Any:
        if name == "inner":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)
