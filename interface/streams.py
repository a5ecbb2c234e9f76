"""The one place that hands out random streams for experiments: validation and test.

A reported number comes from evaluation episodes that no choice has ever seen. So every seed
that draws episodes for evaluation, for calibrating a directional interface that is evaluated,
or for online fine-tuning, comes from here, tagged with its stream:

* "validation": the seeds every earlier choice was made on (preset values, action selection,
  step counts, diagnostics). They are the offsets this code used before the split existed
  (10_000 + seed for evaluation, ...), so those choices stay on the validation side.
* "test": seeds no choice has used. Tables in results/ are written from this stream.

Offline training data (`offline_seed`) is neither: it is what the agents learn from.
The ranges never overlap (tests/test_streams.py checks every value).
"""

from __future__ import annotations

STREAMS = ("validation", "test")
PURPOSES = ("evaluation", "directional_calibration", "online", "recorded_calibration")
"""What a seed is for; each purpose has its own block of seeds in each stream."""

_VALIDATION_BASE = 10_000
"""validation seed = 10_000 * (1 + purpose index) + seed: the offsets used before the split."""
_TEST_BASE = 50_000_000
"""test seed = 50_000_000 + 1_000_000 * purpose index + seed."""
MAX_SEED = 10_000
"""Experiment seeds are 0 .. MAX_SEED - 1 (so the blocks cannot run into each other)."""
MAX_OFFLINE_SEED = 10
MAX_INTERFACES = 1_000


def stream_seed(purpose: str, seed: int, stream: str = "test") -> int:
    """The numpy seed for `purpose` of experiment seed `seed` on `stream`."""
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {STREAMS}, got {stream!r}")
    if purpose not in PURPOSES:
        raise ValueError(f"purpose must be one of {PURPOSES}, got {purpose!r}")
    if not 0 <= int(seed) < MAX_SEED:
        raise ValueError(f"experiment seed must lie in [0, {MAX_SEED}), got {seed}")
    k = PURPOSES.index(purpose)
    if stream == "validation":
        return _VALIDATION_BASE * (1 + k) + int(seed)
    return _TEST_BASE + 1_000_000 * k + int(seed)


def offline_seed(seed: int, interface: int) -> int:
    """Seed of the i-th directional interface (and its 100 episodes) of the offline data."""
    if not 0 <= int(seed) < MAX_OFFLINE_SEED or not 0 <= int(interface) < MAX_INTERFACES:
        raise ValueError(
            f"offline data: seed must lie in [0, {MAX_OFFLINE_SEED}) and interface in "
            f"[0, {MAX_INTERFACES}), got {seed}, {interface}"
        )
    return int(seed) * MAX_INTERFACES + int(interface)


def directional_evaluation_seeds(seed: int, stream: str = "test") -> tuple[object, object]:
    """(calibration, episodes) seeds for `orbit evaluate` of experiment seed `seed`.

    validation: the SeedSequence(seed) children that `orbit evaluate` drew before the split; the
    domain's step length and success radius were chosen on them (results/directional/). test: the
    test stream's directional-calibration and evaluation seeds."""
    import numpy as np

    if stream == "validation":
        calib, episodes = np.random.SeedSequence(int(seed)).spawn(2)
        return calib, episodes
    return (
        stream_seed("directional_calibration", seed, stream),
        stream_seed("evaluation", seed, stream),
    )
