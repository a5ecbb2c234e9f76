"""The scripted collapse the guard tests share (tests/test_finetune_guard.py, test_guard_store.py):
a low-noise scripted navigation user whose commands flip meaning (intended velocity negated)
while `intent.flipped` is set, and the agent those tests fine-tune."""

from __future__ import annotations

from pathlib import Path

from interface.users.command_model import CommandModelConfig
from interface.users.simulated import ScriptedIntent, SimulatedUser

GUARD_AGENT = Path(__file__).parent / "fixtures" / "guard_nav_agent.pt"
"""An ORBIT navigation agent at 95 % with `flippable_user` unflipped, 0 % flipped
(tests/fixtures/make_guard_agent.py made it)."""


class FlippableIntent(ScriptedIntent):
    """The scripted intent, negated while `flipped`: the same commands now mean the opposite."""

    flipped = False

    def velocity(self, states, goals, rng):
        v = super().velocity(states, goals, rng)
        return -v if self.flipped else v


def flippable_user() -> tuple[SimulatedUser, FlippableIntent]:
    """The user and its intent (flip it with `intent.flipped = True`)."""
    intent = FlippableIntent("nav")
    cfg = CommandModelConfig(sigma=0.1, lag_prob=0.0, projection_seed=0)
    return SimulatedUser("nav", cfg, intent), intent
