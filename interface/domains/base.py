"""The one small interface every domain implements.

A domain is a goal-reaching task the user wants done. The interface never sees
the goal; only the simulated user (and the success check) does.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np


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
    max_steps: int = 200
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
