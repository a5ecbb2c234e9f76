"""Users: batched over n parallel episodes (docs/design.md, "Users").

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
from interface.users.factory import USERS, calibration_samples, default_user, make_user
from interface.users.recorded import (
    DEFAULT_GAZE_ROOT,
    PACKAGE_GAZE_ROOT,
    GazeDataMissing,
    GazeRecording,
    RecordedGazeUser,
    ReplayedGazeUser,
    list_participants,
    recording_from_episodes,
)
from interface.users.simulated import SimulatedUser

__all__ = [
    "CALIBRATION_DIRECTIONS",
    "DEFAULT_GAZE_ROOT",
    "PAPER_COMMAND_DEFAULTS",
    "CommandModel",
    "CommandModelConfig",
    "GazeDataMissing",
    "GazeRecording",
    "PACKAGE_GAZE_ROOT",
    "RecordedGazeUser",
    "ReplayedGazeUser",
    "SimulatedUser",
    "USERS",
    "User",
    "calibration_samples",
    "default_user",
    "list_participants",
    "make_user",
    "paper_command_config",
    "recording_from_episodes",
]
