"""The paper's offline data recipe (App. C), the one every command and experiment uses.

K default directional interfaces; interface i is calibrated on its user (users cycled over
the interfaces) and then records M episodes, both drawn from one generator seeded with
`offline_seed(seed, i)` (interface/streams.py). The paper: 10 x 100 navigation episodes,
20 x 100 for Lunar Lander, 12 x 100 for pushing.

`collect_interfaces` yields each interface with its calibration samples and episodes (what
`orbit collect` files in the episode store, studies/collection.py); `collect_offline` keeps
only the episodes, as one dataset in memory (the experiments).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from interface.dataset import Episode, TrajectoryDataset
from interface.directional import DirectionalInterface, GazeEstimator
from interface.domains.base import MAX_STEPS
from interface.streams import offline_seed
from interface.users.base import CALIBRATION_DIRECTIONS, User
from interface.users.factory import SIMULATED_CALIBRATION_SAMPLES


@dataclass
class CollectedInterface:
    """One directional interface of the offline data: its calibration and its episodes."""

    index: int
    """i: the interface's place in the collection."""
    seed: int
    """`offline_seed(seed, i)`: seeds its calibration draws and its episodes."""
    user: User
    interface: DirectionalInterface
    features: np.ndarray
    """(4 * samples, D) float32 calibration commands, direction by direction."""
    targets_xy: np.ndarray
    """(4 * samples, 2) screen targets of those samples."""
    labels: np.ndarray
    """(4 * samples,) direction labels 0..3 (CALIBRATION_DIRECTIONS)."""
    episodes: list[Episode]


def calibrate_directional(
    domain: str, user: User, rng: np.random.Generator, samples_per_direction: int
) -> tuple[DirectionalInterface, np.ndarray, np.ndarray, np.ndarray]:
    """A calibrated directional interface and its labelled samples (features, targets, labels).

    Same draws, in the same order, as `DirectionalInterface.calibrate`, which does not hand its
    samples back."""
    feats, labels = [], []
    for d in range(len(CALIBRATION_DIRECTIONS)):
        feats.append(user.calibration_commands(d, samples_per_direction, rng))
        labels.append(np.full(samples_per_direction, d, np.int64))
    x, k = np.concatenate(feats), np.concatenate(labels)
    targets = CALIBRATION_DIRECTIONS[k]
    return DirectionalInterface(domain, GazeEstimator().fit(x, targets)), x, targets, k


def collect_interfaces(
    domain: str,
    users: Sequence[User],
    n_interfaces: int,
    episodes_per: int,
    seed: int,
    samples_per_direction: int = SIMULATED_CALIBRATION_SAMPLES,
    batch: int = 500,
) -> Iterator[CollectedInterface]:
    """The offline data, one calibrated interface at a time (users[i % len(users)] for i)."""
    from interface.rollout import rollout

    if n_interfaces < 1 or episodes_per < 1:
        raise ValueError("the offline data needs >= 1 interface and >= 1 episode per interface")
    if samples_per_direction < 1:
        raise ValueError("samples_per_direction must be >= 1")
    if not users:
        raise ValueError("the offline data needs at least one user")
    for i in range(n_interfaces):
        s = offline_seed(seed, i)
        rng = np.random.default_rng(s)
        user = users[i % len(users)]
        interface, feats, targets, labels = calibrate_directional(
            domain, user, rng, samples_per_direction
        )
        episodes = rollout(
            domain,
            interface,
            user,
            episodes_per,
            rng,
            batch=batch,
            meta={"seed": s, "interface_index": i},
        )
        yield CollectedInterface(i, s, user, interface, feats, targets, labels, episodes)


def collect_offline(
    domain: str,
    users: Sequence[User],
    n_interfaces: int,
    episodes_per: int,
    seed: int,
    samples_per_direction: int = SIMULATED_CALIBRATION_SAMPLES,
) -> TrajectoryDataset:
    """The offline data in memory: every episode of `collect_interfaces`, in order."""
    episodes = [
        e
        for c in collect_interfaces(
            domain, users, n_interfaces, episodes_per, seed, samples_per_direction
        )
        for e in c.episodes
    ]
    return TrajectoryDataset.from_episodes(episodes, t_max=MAX_STEPS)
