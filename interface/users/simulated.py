"""The paper's simulated user: domain intent -> noisy, lagged, projected 128-D commands."""

from __future__ import annotations

from typing import Any

import numpy as np

from interface.users.base import CALIBRATION_DIRECTIONS, User, check_direction, domain_name
from interface.users.command_model import CommandModel, CommandModelConfig, paper_command_config
from interface.users.intent import intended_velocity


class SimulatedUser(User):
    """Batched simulated user (paper appendix).

    Each step, per episode: with probability lag_prob repeat the previous command
    (never on an episode's first step), otherwise encode the intended velocity.
    Calibration samples are fresh encodings of the calibration direction (no lag:
    the person is staring at a fixed target).
    """

    def __init__(self, domain: Any, config: CommandModelConfig | None = None) -> None:
        super().__init__()
        self.domain = domain_name(domain)
        self.config = config or paper_command_config(self.domain)
        self.model = CommandModel(self.config)
        self.dim = self.config.dim
        self._prev: np.ndarray | None = None

    def _reset_state(self) -> None:
        self._prev = None

    def intended_velocity(self, states: np.ndarray) -> np.ndarray:
        return intended_velocity(self.domain, states, self.goals)

    def command(self, states: np.ndarray) -> np.ndarray:
        states = self._require_reset(states)
        rng = self._rng
        fresh = self.model.encode(self.intended_velocity(states), rng)
        # Draw the lag coin for every episode every step so the random stream does not
        # depend on which episodes lag.
        lag = rng.random(self.n) < self.config.lag_prob
        if self._prev is not None:
            fresh[lag] = self._prev[lag]
        self._prev = fresh
        return fresh.copy()

    def calibration_commands(self, direction: int, n: int, rng: np.random.Generator) -> np.ndarray:
        d = CALIBRATION_DIRECTIONS[check_direction(direction)]
        return self.model.encode(np.repeat(d[None], int(n), axis=0), rng)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "simulated",
            "sigma": self.config.sigma,
            "lag_prob": self.config.lag_prob,
            "dim": self.config.dim,
            "projection_seed": self.config.projection_seed,
        }
