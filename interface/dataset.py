"""One dataset abstraction that every learning algorithm consumes (d3rlpy-style).

An `Episode` is one trajectory as the interface lived it. A `TrajectoryDataset`
is a set of episodes stored as padded arrays, which is what the learning code
slices batches from. The episode store (studies/store) returns a
`TrajectoryDataset`; simulated collection builds one directly.

Reward convention: `rewards[t]` is the *user's* binary label for entering
`next_states[t]`: 1.0 on the step that reached the goal, 0.0 everywhere else.
The learning code derives its own value targets from it (-1/0 per step in
navigation and pushing, 0/1 in Lunar Lander, as in the paper's appendix).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Episode:
    """One trajectory of T steps."""

    domain: str
    """Domain registry name."""
    goal: int
    """The goal the user intended (known in simulation and studies; the learner never reads it)."""
    states: np.ndarray
    """(T, state_dim) float32: s_0 .. s_{T-1}."""
    next_states: np.ndarray
    """(T, state_dim) float32: s_1 .. s_T."""
    commands: np.ndarray
    """(T, command_dim) float32: the user's command signal x_t (128-D gaze features)."""
    actions: np.ndarray
    """(T,) int64: the discrete action the interface took."""
    rewards: np.ndarray
    """(T,) float32: the user's binary reward label (1 on the success step, else 0)."""
    success: bool
    """Whether the episode reached the goal."""
    meta: dict = field(default_factory=dict)
    """Free-form provenance: interface kind/version, user id, seed, episode id..."""

    def __post_init__(self) -> None:
        t = len(self.actions)
        for name in ("states", "next_states", "commands", "rewards"):
            if len(getattr(self, name)) != t:
                raise ValueError(
                    f"Episode.{name} has {len(getattr(self, name))} rows, expected {t}"
                )

    @property
    def length(self) -> int:
        return int(len(self.actions))


@dataclass
class TrajectoryDataset:
    """N episodes padded to the longest one (T_max). Padding is zeros; `mask` marks real steps."""

    domain: str
    states: np.ndarray  # (N, T_max, state_dim) float32
    next_states: np.ndarray  # (N, T_max, state_dim) float32
    commands: np.ndarray  # (N, T_max, command_dim) float32
    actions: np.ndarray  # (N, T_max) int64
    rewards: np.ndarray  # (N, T_max) float32
    lengths: np.ndarray  # (N,) int64
    success: np.ndarray  # (N,) bool
    goals: np.ndarray  # (N,) int64
    meta: list[dict] = field(default_factory=list)

    @property
    def mask(self) -> np.ndarray:
        """(N, T_max) bool: True on real (non-padding) steps."""
        return np.arange(self.states.shape[1])[None, :] < self.lengths[:, None]

    @property
    def n_episodes(self) -> int:
        return int(len(self.lengths))

    @property
    def n_steps(self) -> int:
        return int(self.lengths.sum())

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[-1])

    @property
    def command_dim(self) -> int:
        return int(self.commands.shape[-1])

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Episode], t_max: int | None = None
    ) -> TrajectoryDataset:
        """Pad a list of episodes into arrays (t_max defaults to the longest episode)."""
        if not episodes:
            raise ValueError("cannot build a TrajectoryDataset from zero episodes")
        domains = {e.domain for e in episodes}
        if len(domains) != 1:
            raise ValueError(f"episodes from several domains: {sorted(domains)}")
        n = len(episodes)
        t_max = t_max or max(e.length for e in episodes)
        sd = episodes[0].states.shape[1]
        cd = episodes[0].commands.shape[1]
        out = cls(
            domain=episodes[0].domain,
            states=np.zeros((n, t_max, sd), np.float32),
            next_states=np.zeros((n, t_max, sd), np.float32),
            commands=np.zeros((n, t_max, cd), np.float32),
            actions=np.zeros((n, t_max), np.int64),
            rewards=np.zeros((n, t_max), np.float32),
            lengths=np.array([e.length for e in episodes], np.int64),
            success=np.array([e.success for e in episodes], bool),
            goals=np.array([e.goal for e in episodes], np.int64),
            meta=[dict(e.meta) for e in episodes],
        )
        for i, e in enumerate(episodes):
            t = e.length
            out.states[i, :t] = e.states
            out.next_states[i, :t] = e.next_states
            out.commands[i, :t] = e.commands
            out.actions[i, :t] = e.actions
            out.rewards[i, :t] = e.rewards
        return out

    def episode(self, i: int) -> Episode:
        """The i-th episode, unpadded."""
        t = int(self.lengths[i])
        return Episode(
            domain=self.domain,
            goal=int(self.goals[i]),
            states=self.states[i, :t].copy(),
            next_states=self.next_states[i, :t].copy(),
            commands=self.commands[i, :t].copy(),
            actions=self.actions[i, :t].copy(),
            rewards=self.rewards[i, :t].copy(),
            success=bool(self.success[i]),
            meta=dict(self.meta[i]) if self.meta else {},
        )

    def episodes(self) -> list[Episode]:
        return [self.episode(i) for i in range(self.n_episodes)]

    def subset(self, index: np.ndarray | Sequence[int]) -> TrajectoryDataset:
        """Episodes at `index` (e.g. the first 100 for the Q9 ablation)."""
        idx = np.asarray(index, dtype=np.int64)
        return TrajectoryDataset(
            domain=self.domain,
            states=self.states[idx],
            next_states=self.next_states[idx],
            commands=self.commands[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            lengths=self.lengths[idx],
            success=self.success[idx],
            goals=self.goals[idx],
            meta=[self.meta[i] for i in idx] if self.meta else [],
        )

    def save_npz(self, path: str) -> None:
        """Portable snapshot (for sharing a dataset without the database)."""
        np.savez_compressed(
            path,
            domain=self.domain,
            states=self.states,
            next_states=self.next_states,
            commands=self.commands,
            actions=self.actions,
            rewards=self.rewards,
            lengths=self.lengths,
            success=self.success,
            goals=self.goals,
        )

    @classmethod
    def load_npz(cls, path: str) -> TrajectoryDataset:
        z = np.load(path, allow_pickle=False)
        return cls(
            domain=str(z["domain"]),
            states=z["states"],
            next_states=z["next_states"],
            commands=z["commands"],
            actions=z["actions"],
            rewards=z["rewards"],
            lengths=z["lengths"],
            success=z["success"],
            goals=z["goals"],
            meta=[],
        )
