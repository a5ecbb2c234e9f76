"""One live episode: the environment, the interface driving it, and the steps so far."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gaze.featurizers import FEATURE_DIM
from interface.dataset import Episode
from interface.domains import make_domain


@dataclass
class EpisodeRun:
    """Steps of the running episode; `step` is called from the control thread only."""

    domain_name: str
    interface: Any
    seed: int
    block_index: int
    episode_index: int
    """0-based index among the block's episodes (complete ones so far)."""
    max_steps: int
    meta: dict = field(default_factory=dict)
    started_wall: float = field(default_factory=time.time)
    states: list[np.ndarray] = field(default_factory=list)
    next_states: list[np.ndarray] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    env_success: bool = False
    done: bool = False
    paused: bool = False
    paused_reason: str = ""
    """What the last "paused" message told the participant (a new one goes out when it changes)."""
    paused_ticks: int = 0
    tick_ms: list[float] = field(default_factory=list)
    episode_id: int | None = None
    """Its row in the store, opened (status "open") when the episode starts."""
    steps_queued: int = 0
    """Steps handed to the db thread so far (event loop only)."""
    steps_stored: int = 0
    """Steps committed to the store (db thread only; the end writes steps_stored..length)."""

    def __post_init__(self) -> None:
        self.env = make_domain(self.domain_name)
        self.env.max_steps = self.max_steps
        if hasattr(self.env, "batch"):
            self.env.batch.max_steps = self.max_steps
        self.state = self.env.reset(np.random.default_rng(self.seed))
        self.interface.reset(1)

    @property
    def goal(self) -> int:
        return int(self.env.goal)

    def scene(self) -> dict[str, Any]:
        return self.env.render_state()

    def step(self, features: np.ndarray) -> tuple[int, bool]:
        """Act on the newest features and advance the environment. Returns (action, done)."""
        t0 = time.perf_counter()
        cmd = np.asarray(features, np.float32).reshape(1, -1)
        action = int(self.interface.act(self.state[None].astype(np.float32), cmd)[0])
        result = self.env.step(action)
        self.states.append(self.state.astype(np.float32))
        self.next_states.append(np.asarray(result.state, np.float32))
        self.commands.append(cmd[0].copy())
        self.actions.append(action)
        self.state = np.asarray(result.state, np.float32)
        self.env_success = self.env_success or bool(result.success)
        self.done = bool(result.done)
        self.tick_ms.append((time.perf_counter() - t0) * 1000.0)
        return action, self.done

    @property
    def length(self) -> int:
        return len(self.actions)

    def step_rows(self, t0: int, t1: int) -> tuple[np.ndarray, ...]:
        """(states, next_states, commands, actions, rewards) of steps t0..t1-1 for the store;
        rewards are 0 here (the final reward is set when the episode ends)."""
        sd = int(np.asarray(self.state).shape[-1])
        cd = int(self.commands[0].shape[-1]) if self.commands else FEATURE_DIM
        n = t1 - t0
        return (
            np.stack(self.states[t0:t1]) if n else np.zeros((0, sd), np.float32),
            np.stack(self.next_states[t0:t1]) if n else np.zeros((0, sd), np.float32),
            np.stack(self.commands[t0:t1]) if n else np.zeros((0, cd), np.float32),
            np.asarray(self.actions[t0:t1], np.int64),
            np.zeros(n, np.float32),
        )

    def to_episode(self, success: bool, extra_meta: dict | None = None) -> Episode:
        """The Episode to store; reward 1.0 on the last step when successful (dataset
        convention)."""
        t = self.length
        rewards = np.zeros(t, np.float32)
        if success and t:
            rewards[-1] = 1.0
        states, next_states, commands, actions, _ = self.step_rows(0, t)
        return Episode(
            domain=self.domain_name,
            goal=self.goal,
            states=states,
            next_states=next_states,
            commands=commands,
            actions=actions,
            rewards=rewards,
            success=bool(success),
            meta={
                **self.meta,
                "seed": self.seed,
                "block": self.block_index,
                "episode_index": self.episode_index,
                "env_success": self.env_success,
                "paused_ticks": self.paused_ticks,
                "interface_kind": getattr(self.interface, "kind", "unknown"),
                "interface_version": str(getattr(self.interface, "version", "")),
                "started_at": self.started_wall,
                "ended_at": time.time(),
                **(extra_meta or {}),
            },
        )
