"""What a user wants, per domain: states (n, sd) + goals (n,) -> intended 2-D velocity (n, 2).

- nav: unit direction along a shortest door-to-door path (navigation.intended_velocity).
- pushing: a scripted pusher (pushing.intended_velocity).
- lander: gymnasium's heuristic controller shifted to the goal zone; its discrete
  action is mapped to a 2-D velocity by lander.ACTION_VELOCITIES.
The same 4 screen directions (NAV_ACTIONS indexing: right, up, left, down) are
the calibration targets in every domain.
"""

from __future__ import annotations

import importlib

import numpy as np

from interface.domains import DOMAINS


def intended_velocity(domain: str, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(n, 2) intended velocity of a user in `domain` who wants `goals`."""
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; known: {sorted(DOMAINS)}")
    module = importlib.import_module(DOMAINS[domain][0])
    return module.intended_velocity(np.asarray(states), np.asarray(goals, dtype=np.int64))
