"""One way to make a user from its kind, for every experiment and command.

    make_user("nav")                                   # the paper's PPO user where one ships
    make_user("nav", "scripted", participant=3)        # projection seed 3: one simulated person
    make_user("nav", "recorded", 5, session="offline") # X2T participant 5's offline recording

A stored study participant (`--user store:<db-url>#<study>/<code>`) is made one layer up, in
studies/store/replay.py: interface/ reads no database.
"""

from __future__ import annotations

from pathlib import Path

from interface.users.base import User
from interface.users.recorded import RecordedGazeUser, ReplayedGazeUser
from interface.users.simulated import make_simulated_user, simulated_intent

USERS = ("ppo", "scripted", "recorded")
"""User kinds: the paper's PPO simulated user, the scripted simulated user, or a recorded
X2T participant. "simulated" is read as "scripted" (its old meaning)."""

SIMULATED_CALIBRATION_SAMPLES = 10
"""Calibration samples per direction for a simulated user (the paper's simulation)."""
PERSON_CALIBRATION_SAMPLES = 20
"""Calibration samples per direction for real gaze (X2T recorded 20 per target)."""


def default_user(domain: str) -> str:
    """The paper's PPO simulated user where a trained one ships (interface/users/ppo_policies/),
    else the scripted one (pushing has no PPO user in the paper)."""
    from interface.users.ppo import PAPER_PPO, policy_path

    return "ppo" if domain in PAPER_PPO and policy_path(domain).is_file() else "scripted"


def make_user(
    domain: str,
    kind: str | None = None,
    participant: int | None = None,
    *,
    seed: int = 0,
    session: str = "default",
    root: Path | str | None = None,
    center: bool = False,
) -> User:
    """The user of kind `kind` (None: `default_user(domain)`).

    Simulated ("ppo", "scripted"): the paper's command model; its fixed random projection is
    seeded with `participant`, or with the experiment `seed` when no participant is given
    (one seed = one simulated person). "recorded": X2T participant `participant` (default 0)
    replaying its `session` recording from `root` (default: the shipped data); center: its
    features minus the session's calibration centre (interface/users/recorded.py, CENTERING)."""
    kind = default_user(domain) if kind is None else kind
    intent = simulated_intent(kind)
    if intent is not None:
        proj = seed if participant is None else participant
        return make_simulated_user(domain, intent, projection_seed=proj)
    if kind == "recorded":
        who = 0 if participant is None else participant
        return RecordedGazeUser(domain, who, root=root, session=session, center=center)
    raise ValueError(f"user must be 'ppo', 'scripted' or 'recorded', got {kind!r}")


def calibration_samples(user: User) -> int:
    """Samples per direction to calibrate an interface on `user`: the paper's 10 in
    simulation, 20 with real gaze (a recorded X2T person or a stored study participant)."""
    if isinstance(user, ReplayedGazeUser):
        return PERSON_CALIBRATION_SAMPLES
    return SIMULATED_CALIBRATION_SAMPLES
