"""The paper's simulated command model (appendix, "Simulated user commands").

intended 2-D velocity v_t  ->  v_t + N(0, sigma^2 I)  ->  x_t = ReLU(P (v_t + noise)),
with P a fixed random 128 x 2 matrix drawn from `projection_seed`; with
probability `lag_prob` the user repeats their previous command instead
(the lag is per episode and kept by the user, see SimulatedUser).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PAPER_COMMAND_DEFAULTS: dict[str, tuple[float, float]] = {
    "nav": (1.0, 0.75),
    "lander": (0.25, 0.25),
    # Not from the paper: it has no simulated pushing user (one person's webcam gave the
    # commands). With the navigation values (1, 0.75) the directional interface loses the
    # puck almost always (about 4 % success); sigma 0.7, lag 0.5 puts simulated directional
    # pushing near the paper's webcam directional result (57.9 %). See results/directional/.
    "pushing": (0.7, 0.5),
}
"""domain -> (sigma, lag_prob): the paper's appendix for nav and lander; our choice for pushing."""


@dataclass
class CommandModelConfig:
    """How intended 2-D velocities become 128-D command signals."""

    sigma: float = 1.0
    """Std of the Gaussian noise added to the intended 2-D velocity (paper: 1 nav, 0.25 lander)."""
    lag_prob: float = 0.75
    """Probability of repeating the previous command instead of a fresh one (paper: 0.75 nav, 0.25
    lander)."""
    dim: int = 128
    """Dimension of the command signal (iTracker's last hidden layer has 128 units)."""
    projection_seed: int = 0
    """Seed of the fixed random dim x 2 projection: one seed = one simulated person."""

    def __post_init__(self) -> None:
        if self.sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {self.sigma}")
        if not 0.0 <= self.lag_prob < 1.0:
            raise ValueError(f"lag_prob must lie in [0, 1), got {self.lag_prob}")
        if self.dim < 2:
            raise ValueError(f"dim must be >= 2, got {self.dim}")


def paper_command_config(domain: str, projection_seed: int = 0) -> CommandModelConfig:
    """The paper's command-model defaults for a domain."""
    if domain not in PAPER_COMMAND_DEFAULTS:
        raise ValueError(f"no command-model defaults for domain {domain!r}")
    sigma, lag = PAPER_COMMAND_DEFAULTS[domain]
    return CommandModelConfig(sigma=sigma, lag_prob=lag, projection_seed=projection_seed)


class CommandModel:
    """Noise + fixed random projection + ReLU (no lag: the user keeps that per episode)."""

    def __init__(self, config: CommandModelConfig) -> None:
        self.config = config
        self.projection = np.random.default_rng(config.projection_seed).standard_normal(
            (config.dim, 2)
        )
        """(dim, 2) fixed random projection."""

    def encode(self, velocities: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(n, 2) intended velocities -> (n, dim) float32 commands."""
        v = np.asarray(velocities, dtype=np.float64).reshape(-1, 2)
        noisy = v + self.config.sigma * rng.standard_normal(v.shape)
        return np.maximum(noisy @ self.projection.T, 0.0).astype(np.float32)
