"""The one small interface every domain implements.

A domain is a goal-reaching task the user wants done. The interface never sees
the goal; only the simulated user (and the success check) does.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

MAX_STEPS = 200
"""Episode cut-off: the paper uses 200 steps in every domain. The one definition: the
domains, the study protocols' default and the monitor read it from here."""


@dataclass(frozen=True)
class StepResult:
    """What one environment step returns."""

    state: np.ndarray
    """State after the step, shape (state_dim,), float32."""
    success: bool
    """True when the goal is reached with this step (the user's binary reward)."""
    done: bool
    """True when the episode is over (success, crash, or max_steps reached)."""


class Domain(ABC):
    """A single episode-at-a-time environment.

    Subclasses set the class attributes and implement reset/step/render_state.
    """

    name: str
    """Registry name, e.g. "nav", "pushing", "lander"."""
    state_dim: int
    """Length of the state vector the interface sees."""
    n_actions: int
    """Number of discrete actions."""
    n_goals: int
    """Number of discrete goals the user may intend."""
    max_steps: int = MAX_STEPS
    """Episode cut-off (the paper uses 200 in every domain)."""

    @abstractmethod
    def reset(self, rng: np.random.Generator, goal: int | None = None) -> np.ndarray:
        """Start an episode; draw the goal from rng when None. Returns the state."""

    @abstractmethod
    def step(self, action: int) -> StepResult:
        """Apply one discrete action."""

    @property
    @abstractmethod
    def goal(self) -> int:
        """The current episode's goal index."""

    @abstractmethod
    def render_state(self) -> dict[str, Any]:
        """A JSON-able description of the scene for the browser canvas."""


class BatchDomain(ABC):
    """n independent episodes of one domain stepped together (numpy, for evaluation).

    Episodes that are done stay frozen: their state no longer changes, `step`
    keeps reporting them as done, and `success` only fires on the step that
    reached the goal.
    """

    name: str
    state_dim: int
    n_actions: int
    n_goals: int
    max_steps: int = MAX_STEPS

    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError(f"a batch needs at least one episode, got n={n}")
        self.n = int(n)
        self.goals = np.zeros(self.n, np.int64)
        """(n,) goal index of each episode."""
        self.steps = np.zeros(self.n, np.int64)
        """(n,) steps taken so far in each episode."""
        self.done = np.ones(self.n, bool)
        """(n,) True once an episode has ended (before the first reset: all done)."""
        self.succeeded = np.zeros(self.n, bool)
        """(n,) True once an episode has reached its goal."""

    def _draw_goals(self, rng: np.random.Generator, goals: np.ndarray | None) -> np.ndarray:
        if goals is None:
            return rng.integers(0, self.n_goals, size=self.n).astype(np.int64)
        goals = np.asarray(goals, dtype=np.int64).reshape(-1)
        if goals.shape != (self.n,):
            raise ValueError(f"goals must have shape ({self.n},), got {goals.shape}")
        if goals.min() < 0 or goals.max() >= self.n_goals:
            raise ValueError(f"goal indices must lie in [0, {self.n_goals}), got {goals}")
        return goals

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions).reshape(-1)
        if actions.shape != (self.n,):
            raise ValueError(f"actions must have shape ({self.n},), got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer):
            if not np.all(np.mod(actions, 1) == 0):
                raise ValueError(f"actions must be integers, got {actions}")
        actions = actions.astype(np.int64)
        if actions.min() < 0 or actions.max() >= self.n_actions:
            raise ValueError(f"actions must lie in [0, {self.n_actions}), got {actions}")
        return actions

    @abstractmethod
    def reset(self, rng: np.random.Generator, goals: np.ndarray | None = None) -> np.ndarray:
        """Start all n episodes (goals drawn from rng when None). Returns states (n, state_dim)."""

    @abstractmethod
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply (n,) actions. Returns (states (n, sd), success (n,), done (n,))."""

    @abstractmethod
    def render_state(self, i: int) -> dict[str, Any]:
        """JSON-able scene of episode i (same format as the single-episode domain)."""


class SingleFromBatch(Domain):
    """A single-episode `Domain` backed by a batch of one, so both share one dynamics code path."""

    batch_cls: type[BatchDomain]

    def __init__(self, **kwargs: Any) -> None:
        self._batch = self.batch_cls(1, **kwargs)
        self.name = self._batch.name
        self.state_dim = self._batch.state_dim
        self.n_actions = self._batch.n_actions
        self.n_goals = self._batch.n_goals
        self.max_steps = self._batch.max_steps
        self._state: np.ndarray | None = None

    @property
    def batch(self) -> BatchDomain:
        return self._batch

    def reset(self, rng: np.random.Generator, goal: int | None = None) -> np.ndarray:
        goals = None if goal is None else np.array([int(goal)])
        self._state = self._batch.reset(rng, goals)[0].copy()
        return self._state.copy()

    def step(self, action: int) -> StepResult:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._batch.done[0]:
            raise RuntimeError("episode is over; call reset()")
        states, success, done = self._batch.step(np.array([action]))
        self._state = states[0].copy()
        return StepResult(state=self._state.copy(), success=bool(success[0]), done=bool(done[0]))

    @property
    def goal(self) -> int:
        return int(self._batch.goals[0])

    @property
    def steps(self) -> int:
        return int(self._batch.steps[0])

    def render_state(self) -> dict[str, Any]:
        return self._batch.render_state(0)
