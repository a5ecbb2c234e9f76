"""Users: batched over n parallel episodes (CONTRACTS.md).

`User.reset(goals, rng)`, `User.command(states) -> (n, 128)`,
`User.calibration_commands(direction, n, rng) -> (n, 128)`.
"""

from interface.users.base import CALIBRATION_DIRECTIONS, User
from interface.users.command_model import (
    PAPER_COMMAND_DEFAULTS,
    CommandModel,
    CommandModelConfig,
    paper_command_config,
)
from interface.users.recorded import DEFAULT_GAZE_ROOT, GazeDataMissing, RecordedGazeUser
from interface.users.simulated import SimulatedUser

__all__ = [
    "CALIBRATION_DIRECTIONS",
    "DEFAULT_GAZE_ROOT",
    "PAPER_COMMAND_DEFAULTS",
    "CommandModel",
    "CommandModelConfig",
    "GazeDataMissing",
    "RecordedGazeUser",
    "SimulatedUser",
    "User",
    "paper_command_config",
]
