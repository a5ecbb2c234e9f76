"""The trajectory encoder's VIB term (Eqn. 3, a mean over the batch's real steps) must leave out
the padding after each trajectory's end. In a batch of unequal lengths the padded steps carry
posteriors too, so a VIB over every step is another number. The orbit mutant that dropped the
mask (`vib_loss(mu, std, None)` in `encoder_loss`) survived every other test
(results/mutation/README.md). The KL is worked out here from the posteriors encoder_loss
returns, over the steps t < length of each trajectory."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from interface.dataset import Episode, TrajectoryDataset
from interface.orbit import OrbitAgent, make_config
from interface.orbit.data import TrajectoryTensors

CD = 6
P = importlib.import_module("interface.orbit.pretrain")  # the package exports pretrain()


def test_encoder_loss_vib_is_the_kl_mean_over_real_steps_only():
    cfg = make_config(
        "pushing", "orbit", "tiny", command_dim=CD, traj_gru_hidden=16, traj_embed_hidden=16
    )
    rng = np.random.default_rng(4)
    eps = []
    for i, n in enumerate([2, 7, 4, 7]):  # unequal lengths: the short ones are padded to 7
        s = rng.normal(size=(n + 1, 4)).astype(np.float32)
        r = np.zeros(n, np.float32)
        r[-1] = float(i % 2 == 0)
        eps.append(
            Episode(
                "pushing",
                0,
                s[:-1],
                s[1:],
                rng.normal(size=(n, CD)).astype(np.float32),
                rng.integers(0, 8, n),
                r,
                bool(i % 2 == 0),
                {},
            )
        )
    data = TrajectoryTensors.from_dataset(TrajectoryDataset.from_episodes(eps), cfg)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    with torch.no_grad():
        loss, logs, _, valid = P.encoder_loss(
            agent, data, cfg, torch.Generator().manual_seed(0), use_nda=False
        )
    mu, std = logs["_mu"].double(), logs["_std"].double()
    lengths = [2, 7, 4, 7]
    assert valid.tolist() == [[t < n for t in range(7)] for n in lengths]
    # KL(N(mu, std^2) || N(0, 1)) summed over latent dimensions, at each step
    kl = 0.5 * (mu.pow(2) + std.pow(2) - 1.0 - 2.0 * std.log()).sum(-1)
    real = torch.cat([kl[i, :n] for i, n in enumerate(lengths)])
    assert logs["vib"] == pytest.approx(real.mean().item(), rel=1e-5)
    # the padding changes the number: a VIB over every step would be another value
    assert abs(kl.mean().item() - real.mean().item()) > 1e-3 * abs(real.mean().item())
