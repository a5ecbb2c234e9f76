"""The paper's simulated user: a PPO agent whose sampled action is the user's intent.

Paper appendix ("Simulation Experiments"): PPO with Stable-Baselines3's defaults, a policy of
2 x 32 ReLU units, entropy coefficient 0.01, 2048 environment steps per update in navigation
and 8192 in Lunar Lander, 3M and 1M timesteps, and actions *sampled* from the policy. The
sampled action is the intended 2-D velocity that the command model then turns into a noisy,
lagged, projected 128-D command (`SimulatedUser`).

What the paper leaves open, chosen here (docs/design.md lists them):
* Navigation intent task: observation (x, y, one-hot goal); action a 2-D velocity in [-1, 1]^2
  (SB3 clips the Gaussian sample to the box); the point moves `STEP_LENGTH * a / max(|a|, 1)`
  with the domain's wall sliding; reward 1 on reaching the goal (the user's only signal is
  success), episode cut at the domain's 200 steps (truncation, not termination).
* Lunar Lander intent task: the domain's own lander (flat terrain, 5 zones, goal zone drawn per
  episode) with observation (8-D state, one-hot goal zone) and gymnasium's 4 discrete actions;
  reward = gymnasium's shaped reward with the pad moved to the goal zone (`lander.py`), plus the
  domain's success. The sampled discrete action becomes a 2-D velocity via ACTION_VELOCITIES.
* 2048 steps per update are collected as 64 environments x 32 steps (nav) and 8192 as 16 x 512
  (lander): the same data per update as one environment x 2048 / 8192, stepped together because
  one batched step of the four-rooms costs about as much as one single step.

The trained policies are small (a few KB of weights) and ship with the package in
`interface/users/ppo_policies/` (`orbit user train` made them; its README has the commands).
At run time only the policy network is used, and actions are sampled with the user's own numpy
generator, so a seed fixes every command.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

POLICY_DIR = Path(__file__).resolve().parent / "ppo_policies"
"""Where the committed PPO users live: <domain>.npz (weights) and <domain>.json (provenance)."""


@dataclass(frozen=True)
class PPOSettings:
    """The paper's PPO settings for one domain (SB3 defaults for everything not listed)."""

    timesteps: int
    """Total environment steps (paper: 3M navigation, 1M Lunar Lander)."""
    n_envs: int
    """Parallel environments (our choice; n_envs * n_steps = the paper's steps per update)."""
    n_steps: int
    """Steps per environment per update."""
    ent_coef: float = 0.01
    """Entropy coefficient (paper)."""
    net_arch: tuple[int, ...] = (32, 32)
    """Policy (and value) hidden layers, ReLU (paper: 2 x 32)."""


PAPER_PPO: dict[str, PPOSettings] = {
    "nav": PPOSettings(timesteps=3_000_000, n_envs=64, n_steps=32),
    "lander": PPOSettings(timesteps=1_000_000, n_envs=16, n_steps=512),
}


# ---------------------------------------------------------------- inference (numpy only)
class PPOPolicy:
    """The actor of a trained SB3 PPO policy as plain numpy: obs -> action distribution.

    Saved as an .npz with layer weights `w0, b0, w1, b1, ...` (ReLU between, none after the
    last), `kind` ("gaussian" with `log_std`, or "categorical").
    """

    def __init__(
        self, weights: dict[str, np.ndarray], kind: str, meta: dict[str, Any] | None = None
    ):
        n = sum(1 for k in weights if k.startswith("w"))
        self.layers = [
            (np.asarray(weights[f"w{i}"], np.float64), np.asarray(weights[f"b{i}"], np.float64))
            for i in range(n)
        ]
        if kind not in ("gaussian", "categorical"):
            raise ValueError(f"unknown PPO policy kind {kind!r}")
        self.kind = kind
        self.log_std = np.asarray(weights["log_std"], np.float64) if kind == "gaussian" else None
        self.meta = dict(meta or {})
        self.obs_dim = self.layers[0][0].shape[1]

    def head(self, obs: np.ndarray) -> np.ndarray:
        """(n, obs_dim) -> (n, action_dim) Gaussian means or categorical logits."""
        h = np.asarray(obs, np.float64)
        for i, (w, b) in enumerate(self.layers):
            h = h @ w.T + b
            if i < len(self.layers) - 1:
                h = np.maximum(h, 0.0)
        return h

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sampled actions (the paper samples): Gaussian clipped to [-1, 1], or category index."""
        out = self.head(obs)
        if self.kind == "gaussian":
            a = out + np.exp(self.log_std) * rng.standard_normal(out.shape)
            return np.clip(a, -1.0, 1.0)
        z = out - out.max(axis=1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(axis=1, keepdims=True)
        u = rng.random((len(p), 1))
        return np.minimum((p.cumsum(axis=1) < u).sum(axis=1), p.shape[1] - 1).astype(np.int64)

    def save(self, path: Path) -> None:
        arrays = {f"w{i}": w.astype(np.float32) for i, (w, _) in enumerate(self.layers)}
        arrays.update({f"b{i}": b.astype(np.float32) for i, (_, b) in enumerate(self.layers)})
        if self.log_std is not None:
            arrays["log_std"] = self.log_std.astype(np.float32)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, kind=np.array(self.kind), **arrays)
        path.with_suffix(".json").write_text(json.dumps(self.meta, indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> PPOPolicy:
        if not path.is_file():
            raise FileNotFoundError(
                f"no PPO user policy at {path}: train one with `orbit user train --domain ...`"
            )
        with np.load(path) as f:
            kind = str(f["kind"])
            weights = {k: f[k] for k in f.files if k != "kind"}
        meta_path = path.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        return cls(weights, kind, meta)

    @classmethod
    def from_sb3(cls, model: Any, meta: dict[str, Any] | None = None) -> PPOPolicy:
        """Extract the actor (mlp_extractor.policy_net + action_net) of an SB3 PPO model."""
        import torch

        pol = model.policy
        linears = [m for m in pol.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
        linears.append(pol.action_net)
        w = {}
        for i, lin in enumerate(linears):
            w[f"w{i}"] = lin.weight.detach().cpu().numpy()
            w[f"b{i}"] = lin.bias.detach().cpu().numpy()
        kind = "gaussian" if hasattr(pol, "log_std") else "categorical"
        if kind == "gaussian":
            w["log_std"] = pol.log_std.detach().cpu().numpy()
        return cls(w, kind, meta)


def policy_path(domain: str, root: Path | None = None) -> Path:
    return (root or POLICY_DIR) / f"{domain}.npz"


_CACHE: dict[Path, PPOPolicy] = {}


def load_policy(domain: str, root: Path | None = None) -> PPOPolicy:
    """The committed PPO user of `domain` (cached per path)."""
    path = policy_path(domain, root)
    if path not in _CACHE:
        _CACHE[path] = PPOPolicy.load(path)
    return _CACHE[path]


# ---------------------------------------------------------------- intents
def one_hot(goals: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((len(goals), n))
    out[np.arange(len(goals)), np.asarray(goals, np.int64)] = 1.0
    return out


def nav_observation(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """PPO user's navigation observation: (x, y, one-hot goal of 4)."""
    return np.concatenate([np.asarray(states, np.float64).reshape(-1, 2), one_hot(goals, 4)], 1)


def lander_observation(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """PPO user's lander observation: (8-D state, one-hot goal zone of 5)."""
    from interface.domains.lander import N_ZONES

    return np.concatenate(
        [np.asarray(states, np.float64).reshape(-1, 8), one_hot(goals, N_ZONES)], 1
    )


OBSERVATIONS = {"nav": nav_observation, "lander": lander_observation}


class PPOIntent:
    """Intended 2-D velocity = the PPO user's sampled action (lander: its velocity)."""

    kind = "ppo"

    def __init__(self, domain: str, policy: PPOPolicy | None = None) -> None:
        if domain not in OBSERVATIONS:
            raise ValueError(
                f"no PPO simulated user for domain {domain!r} (have {sorted(OBSERVATIONS)})"
            )
        self.domain = domain
        self.policy = policy or load_policy(domain)

    def velocity(
        self, states: np.ndarray, goals: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        a = self.policy.sample(OBSERVATIONS[self.domain](states, goals), rng)
        if self.domain == "lander":
            from interface.domains.lander import ACTION_VELOCITIES

            return np.asarray(ACTION_VELOCITIES, np.float64)[a]
        return a

    def describe(self) -> dict[str, Any]:
        return {"intent": "ppo", "policy": self.policy.meta.get("name", self.domain)}
