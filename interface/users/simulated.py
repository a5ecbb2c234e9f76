"""The paper's simulated user: an intent -> noisy, lagged, projected 128-D commands.

The intent is the user's desired 2-D velocity. The paper's is a PPO agent whose actions are
sampled (`interface.users.ppo.PPOIntent`, `make_simulated_user(domain, "ppo")`); the scripted
shortest-path intent (`ScriptedIntent`, the default of `SimulatedUser`) is a second, labelled
user: deterministic, so each of its commands says more than the paper's user's would.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from interface.users.base import CALIBRATION_DIRECTIONS, User, check_direction, domain_name
from interface.users.command_model import CommandModel, CommandModelConfig, paper_command_config
from interface.users.intent import intended_velocity


class ScriptedIntent:
    """The domain's scripted intent (nav: shortest path through the doors; see intent.py)."""

    kind = "scripted"

    def __init__(self, domain: str) -> None:
        self.domain = domain

    def velocity(
        self, states: np.ndarray, goals: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        return intended_velocity(self.domain, states, goals)

    def describe(self) -> dict[str, Any]:
        return {"intent": "scripted"}


class SimulatedUser(User):
    """Batched simulated user (paper appendix).

    Each step, per episode: with probability lag_prob repeat the previous command
    (never on an episode's first step), otherwise encode the intended velocity.
    Calibration samples are fresh encodings of the calibration direction (no lag:
    the person is staring at a fixed target).
    """

    def __init__(
        self, domain: Any, config: CommandModelConfig | None = None, intent: Any | None = None
    ) -> None:
        super().__init__()
        self.domain = domain_name(domain)
        self.intent = intent or ScriptedIntent(self.domain)
        """Anything with velocity(states, goals, rng) -> (n, 2) and describe()."""
        self.config = config or paper_command_config(self.domain)
        self.model = CommandModel(self.config)
        self.dim = self.config.dim
        self._prev: np.ndarray | None = None

    def _reset_state(self) -> None:
        self._prev = None

    def intended_velocity(self, states: np.ndarray) -> np.ndarray:
        return self.intent.velocity(states, self.goals, self._rng)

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
            **self.intent.describe(),
        }


SIMULATED_INTENTS = ("ppo", "scripted")
"""Simulated users: "ppo" (the paper's) and "scripted"."""


def simulated_intent(kind: str) -> str | None:
    """The intent a user kind names ("simulated" is the old name of "scripted"), or None when
    the kind is not a simulated user."""
    if kind == "simulated":
        return "scripted"
    return kind if kind in SIMULATED_INTENTS else None


def make_simulated_user(
    domain: str, intent: str = "ppo", projection_seed: int = 0
) -> SimulatedUser:
    """The paper's command model (sigma, lag, projection seed) over the chosen intent."""
    if intent == "ppo":
        from interface.users.ppo import PPOIntent

        it: Any = PPOIntent(domain)
    elif intent == "scripted":
        it = ScriptedIntent(domain)
    else:
        raise ValueError(f"simulated intent must be one of {SIMULATED_INTENTS}, got {intent!r}")
    return SimulatedUser(domain, paper_command_config(domain, projection_seed), it)
