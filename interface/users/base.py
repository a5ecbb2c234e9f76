"""The user contract (docs/design.md, "Users"): batched over n parallel episodes."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from interface.domains import DOMAINS
from interface.domains.navigation import NAV_ACTIONS

CALIBRATION_DIRECTIONS = NAV_ACTIONS
"""(4, 2) screen directions a user is asked to look at during calibration
(0 right, 1 up, 2 left, 3 down; y up), as unit gaze positions."""
CALIBRATION_TARGETS: dict[str, int] = {"right": 0, "top": 1, "left": 2, "bottom": 3}
"""Calibration targets by the names protocols and the web pages use -> their index into
CALIBRATION_DIRECTIONS (also the NAV_ACTIONS action of that half of the screen). The one
definition: the live calibration and the recording client derive theirs from it."""


def domain_name(domain: Any) -> str:
    """Accept a registry name or a (batch) domain object."""
    name = domain if isinstance(domain, str) else getattr(domain, "name", None)
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; known: {sorted(DOMAINS)}")
    return name


class User(ABC):
    """Produces one 128-D command per episode per step."""

    domain: str
    dim: int = 128

    def __init__(self) -> None:
        self.goals = np.zeros(0, np.int64)
        self._rng: np.random.Generator | None = None

    @property
    def n(self) -> int:
        return int(len(self.goals))

    def reset(self, goals: np.ndarray, rng: np.random.Generator) -> None:
        """Start n episodes whose intended goals are `goals`; rng drives all later noise."""
        self.goals = np.asarray(goals, dtype=np.int64).reshape(-1)
        self._rng = rng
        self._reset_state()

    def _require_reset(self, states: np.ndarray) -> np.ndarray:
        if self._rng is None:
            raise RuntimeError("call reset(goals, rng) before command()")
        states = np.asarray(states)
        if states.ndim != 2 or len(states) != self.n:
            raise ValueError(f"states must have shape ({self.n}, state_dim), got {states.shape}")
        return states

    @abstractmethod
    def _reset_state(self) -> None:
        """Clear per-episode state (lag memory, replay position...)."""

    @abstractmethod
    def command(self, states: np.ndarray) -> np.ndarray:
        """(n, sd) states -> (n, 128) float32 commands for the current step."""

    @abstractmethod
    def calibration_commands(self, direction: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 128) features while looking at calibration target `direction` (NAV_ACTIONS
        indexing)."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """JSON-able identity of this user (goes into Episode.meta)."""


def check_direction(direction: int) -> int:
    if int(direction) not in range(len(CALIBRATION_DIRECTIONS)):
        raise ValueError(
            f"calibration direction must be 0..3 (right, up, left, down), got {direction}"
        )
    return int(direction)
