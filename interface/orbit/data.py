"""Batch sampling from a TrajectoryDataset (kept apart from networks and trainers)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from interface.dataset import Episode, TrajectoryDataset
from interface.orbit.config import OrbitConfig


@dataclass
class TrajectoryTensors:
    """A TrajectoryDataset as torch tensors plus the value-learning targets ORBIT derives."""

    states: torch.Tensor  # (N,T,sd)
    next_states: torch.Tensor  # (N,T,sd)
    commands: torch.Tensor  # (N,T,cd)
    actions: torch.Tensor  # (N,T) int64
    labels: torch.Tensor  # (N,T) user's binary success label (1 on the success step)
    value_rewards: torch.Tensor  # (N,T) -1/0 (nav, pushing) or 0/1 (lander)
    terminals: torch.Tensor  # (N,T) 1 where the MDP ends (no bootstrap)
    lengths: torch.Tensor  # (N,)
    success: torch.Tensor  # (N,) bool
    flat_b: torch.Tensor  # (M,) trajectory index of every real step
    flat_t: torch.Tensor  # (M,) time index of every real step

    @property
    def flat_index(self) -> torch.Tensor:
        """(N,T) position of step (b, t) in flat_b/flat_t (-1 on padding)."""
        if getattr(self, "_flat_index", None) is None:
            dev = self.labels.device
            idx = torch.full(self.labels.shape, -1, dtype=torch.int64, device=dev)
            idx[self.flat_b, self.flat_t] = torch.arange(self.n_steps, device=dev)
            self._flat_index = idx
        return self._flat_index

    @property
    def n(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def t_max(self) -> int:
        return int(self.states.shape[1])

    @property
    def n_steps(self) -> int:
        return int(self.flat_b.shape[0])

    @classmethod
    def from_dataset(cls, data: TrajectoryDataset, cfg: OrbitConfig) -> TrajectoryTensors:
        if data.state_dim != cfg.state_dim or data.command_dim != cfg.command_dim:
            raise ValueError(
                f"dataset has state_dim={data.state_dim}, command_dim={data.command_dim}; config "
                f"expects {cfg.state_dim}, {cfg.command_dim}"
            )
        if data.n_episodes and int(data.actions.max()) >= cfg.n_actions:
            raise ValueError(
                f"dataset has action {int(data.actions.max())} >= n_actions={cfg.n_actions}"
            )
        lengths = torch.as_tensor(data.lengths, dtype=torch.int64)
        T = data.states.shape[1]
        mask = torch.arange(T)[None, :] < lengths[:, None]
        labels = torch.as_tensor(data.rewards, dtype=torch.float32) * mask
        if cfg.reward_scheme == "neg":
            value_rewards = (labels - 1.0) * mask  # -1 per step, 0 on the success step
        elif cfg.reward_scheme == "binary":
            value_rewards = labels.clone()
        else:
            raise ValueError(f"unknown reward scheme {cfg.reward_scheme!r}")
        last = torch.zeros_like(labels)
        last[torch.arange(len(lengths)), (lengths - 1).clamp_min(0)] = 1.0
        success = torch.as_tensor(data.success, dtype=torch.bool)
        terminals = (labels > 0.5).float()
        if not cfg.timeout_bootstraps:
            terminals = torch.maximum(terminals, last)
        fb, ft = mask.nonzero(as_tuple=True)
        return cls(
            states=torch.as_tensor(data.states, dtype=torch.float32),
            next_states=torch.as_tensor(data.next_states, dtype=torch.float32),
            commands=torch.as_tensor(data.commands, dtype=torch.float32),
            actions=torch.as_tensor(data.actions, dtype=torch.int64),
            labels=labels,
            value_rewards=value_rewards,
            terminals=terminals,
            lengths=lengths,
            success=success,
            flat_b=fb,
            flat_t=ft,
        )

    @classmethod
    def from_episodes(
        cls, episodes: list[Episode], cfg: OrbitConfig, t_max: int
    ) -> TrajectoryTensors:
        return cls.from_dataset(TrajectoryDataset.from_episodes(episodes, t_max=t_max), cfg)

    def to(self, device: str | torch.device) -> TrajectoryTensors:
        """Every tensor on `device` (itself when they are there already)."""
        if self.lengths.device == torch.device(device):
            return self
        fields = {f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)}
        return TrajectoryTensors(**fields)

    def subset(self, idx: torch.Tensor) -> TrajectoryTensors:
        """Trajectories idx, cropped to their longest length (cheaper GRU passes)."""
        lengths = self.lengths[idx]
        T = int(lengths.max())
        mask = torch.arange(T, device=lengths.device)[None, :] < lengths[:, None]
        fb, ft = mask.nonzero(as_tuple=True)
        return TrajectoryTensors(
            states=self.states[idx, :T],
            next_states=self.next_states[idx, :T],
            commands=self.commands[idx, :T],
            actions=self.actions[idx, :T],
            labels=self.labels[idx, :T],
            value_rewards=self.value_rewards[idx, :T],
            terminals=self.terminals[idx, :T],
            lengths=lengths,
            success=self.success[idx],
            flat_b=fb,
            flat_t=ft,
        )

    def sample_trajectories(self, n: int, gen: torch.Generator) -> torch.Tensor:
        return torch.randint(0, self.n, (n,), generator=gen, device=gen.device)

    def sample_steps(self, n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """n (b, t) pairs uniformly over all real steps."""
        i = torch.randint(0, self.n_steps, (n,), generator=gen, device=gen.device)
        return self.flat_b[i], self.flat_t[i]

    def windows(
        self, b: torch.Tensor, t: torch.Tensor, window: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """History windows (s_i, x_i) for i in [t-W+1, t]: states (n,W,sd), commands (n,W,cd),
        mask (n,W)."""
        offs = torch.arange(-window + 1, 1, device=t.device)
        idx = t[:, None] + offs[None, :]
        mask = idx >= 0
        idx = idx.clamp_min(0)
        bb = b[:, None].expand_as(idx)
        return self.states[bb, idx], self.commands[bb, idx], mask


def merge(a: TrajectoryTensors, b: TrajectoryTensors) -> TrajectoryTensors:
    """Concatenate two sets of trajectories (padding the shorter time axis)."""
    T = max(a.t_max, b.t_max)

    def pad(x: torch.Tensor) -> torch.Tensor:
        if x.shape[1] == T:
            return x
        shape = list(x.shape)
        shape[1] = T - x.shape[1]
        return torch.cat([x, x.new_zeros(shape)], 1)

    lengths = torch.cat([a.lengths, b.lengths])
    mask = torch.arange(T)[None, :] < lengths[:, None]
    fb, ft = mask.nonzero(as_tuple=True)
    fields = (
        "states",
        "next_states",
        "commands",
        "actions",
        "labels",
        "value_rewards",
        "terminals",
    )
    return TrajectoryTensors(
        **{f: torch.cat([pad(getattr(a, f)), pad(getattr(b, f))]) for f in fields},
        lengths=lengths,
        success=torch.cat([a.success, b.success]),
        flat_b=fb,
        flat_t=ft,
    )
