"""OrbitAgent: the trained networks, self-describing checkpoints, and the batched Interface."""

from __future__ import annotations

import copy
import hashlib
import importlib.metadata as md
import io
import os
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch
from torch import nn

from interface.orbit.config import OrbitConfig
from interface.orbit.networks import (
    Discriminator,
    HistoryEncoder,
    Policy,
    QNetwork,
    RewardDecoder,
    TrajectoryEncoder,
    VNetwork,
    value_cond_dim,
)
from interface.orbit.variants import variant_spec

CHECKPOINT_FORMAT = "orbit-checkpoint"
CHECKPOINT_VERSION = 2
"""2: beta2 is an AWR temperature (OrbitConfig.beta2_convention). Version 1 checkpoints were
trained with exp(beta2 * A); they load with beta2_convention = "inverse_temperature"."""
SUPPORTED_CHECKPOINT_VERSIONS = (1, 2)

POLICY_MODULES = ("policy", "hist_encoder")
"""What the live interface needs (and what FineTuner swaps in atomically)."""


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or not an ORBIT checkpoint."""


def _versions() -> dict[str, str]:
    out = {"torch": str(torch.__version__), "numpy": str(np.__version__)}
    try:
        out["orbit-hmi"] = md.version("orbit-hmi")
    except md.PackageNotFoundError:
        out["orbit-hmi"] = "unknown"
    return out


def uses_history_encoder(cfg: OrbitConfig) -> bool:
    return variant_spec(cfg).history_encoder


def uses_trajectory_encoder(cfg: OrbitConfig) -> bool:
    return variant_spec(cfg).trajectory_encoder


class OrbitAgent(nn.Module):
    """All networks of one ORBIT run (which ones exist depends on the variant)."""

    def __init__(self, cfg: OrbitConfig):
        super().__init__()
        self.cfg = cfg
        cond = value_cond_dim(cfg)
        if uses_trajectory_encoder(cfg):
            self.traj_encoder = TrajectoryEncoder(cfg)
            self.decoder = RewardDecoder(cfg)
        if cfg.use_discriminator:
            self.discriminator = Discriminator(cfg)
        if variant_spec(cfg).has_values:
            self.q = QNetwork(cfg, cond)
            self.q_target = copy.deepcopy(self.q).requires_grad_(False)
            self.v = VNetwork(cfg, cond)
        if uses_history_encoder(cfg):
            self.hist_encoder = HistoryEncoder(cfg)
        self.policy = Policy(cfg, cond)
        self.meta: dict = {}
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:  # locks cannot be copied (deepcopy, pickling)
        state = self.__dict__.copy()
        state.pop("_lock", None)
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self._lock = threading.Lock()

    # ---- checkpoints
    def checkpoint(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "domain": self.cfg.domain,
            "variant": self.cfg.variant,
            "config": self.cfg.to_dict(),
            "versions": _versions(),
            "meta": self.meta,
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
        }

    def save(self, path: str | Path) -> Path:
        """Write atomically so neither a crash nor a power cut leaves half a checkpoint: a
        unique temporary file in the same directory (two writers never share one), fsync'd,
        renamed over `path`, then the directory fsync'd (the rename itself is durable)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        tmp = Path(tmp_name)
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(self.checkpoint(), f)
                f.flush()
                os.fsync(f.fileno())
            tmp.replace(path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        try:
            dir_fd = os.open(path.parent, os.O_RDONLY)
        except OSError:  # no directory handles (some platforms): the rename is done anyway
            return path
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return path

    @classmethod
    def load(cls, path: str | Path) -> OrbitAgent:
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"checkpoint not found: {path}")
        try:
            ck = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises several types for truncated/garbage files
            raise CheckpointError(
                f"{path} is not a readable torch checkpoint ({type(e).__name__}: {e})"
            ) from e
        return cls.from_checkpoint(ck, source=str(path))

    @classmethod
    def from_checkpoint(cls, ck: dict, source: str = "<memory>") -> OrbitAgent:
        if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"{source} is not an ORBIT checkpoint (no format={CHECKPOINT_FORMAT!r})"
            )
        version = ck.get("format_version")
        if version not in SUPPORTED_CHECKPOINT_VERSIONS:
            raise CheckpointError(
                f"{source}: checkpoint format version {ck.get('format_version')} "
                f"is not supported (expected one of {SUPPORTED_CHECKPOINT_VERSIONS})"
            )
        try:
            config = dict(ck["config"])
            if version == 1:  # trained with exp(beta2 * A): keep that meaning
                config.setdefault("beta2_convention", "inverse_temperature")
            cfg = OrbitConfig.from_dict(config)
            agent = cls(cfg)
            agent.load_state_dict(ck["state_dict"], strict=True)
        except (KeyError, ValueError, RuntimeError, TypeError) as e:
            raise CheckpointError(f"{source}: checkpoint does not match its config ({e})") from e
        agent.meta = dict(ck.get("meta", {}))
        return agent.eval()

    def fingerprint(self) -> str:
        """Short hash of the policy weights (the interface `version`)."""
        buf = io.BytesIO()
        torch.save(self.policy_state_dict(), buf)
        return hashlib.sha1(buf.getvalue()).hexdigest()[:12]

    # ---- policy weights for the live server's atomic swap
    def policy_state_dict(self) -> dict[str, torch.Tensor]:
        """Deep copy of the weights the interface acts with (policy + history encoder)."""
        with self._lock:
            return {
                k: v.detach().clone()
                for k, v in self.state_dict().items()
                if k.split(".")[0] in POLICY_MODULES
                or k.startswith("traj_encoder.")
                and variant_spec(self.cfg).acts_on == "trajectory_gru"
            }

    def load_policy_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        """Swap in new acting weights under a lock (act() holds the same lock)."""
        with self._lock:
            missing = self.load_state_dict(sd, strict=False)
            if missing.unexpected_keys:
                raise ValueError(f"unexpected keys in policy state dict: {missing.unexpected_keys}")

    def as_interface(self, seed: int = 0) -> OrbitInterface:
        return OrbitInterface(self, seed)


class OrbitInterface:
    """Batched Interface (CONTRACTS): reset(n), act(states (n,sd), commands (n,cd)) -> (n,) int64.

    Keeps each episode's sliding window of the last `history_window` (s, x) for e_eta (or the
    GRU state for the no-history-encoder ablation). Thread-safe against weight swaps.
    """

    def __init__(self, agent: OrbitAgent, seed: int = 0):
        self.agent = agent
        self.gen = torch.Generator().manual_seed(seed)  # action sampling: same seed, same actions
        self.cfg = agent.cfg
        self.acts_on = variant_spec(self.cfg).acts_on
        self.kind = "orbit" if self.cfg.variant == "orbit" else f"orbit:{self.cfg.variant}"
        self.version = agent.fingerprint()
        self.n = 0

    def reset(self, n: int) -> None:
        c = self.cfg
        self.n = n
        self.count = torch.zeros(n, dtype=torch.int64)
        self.win_s = torch.zeros(n, c.history_window, c.state_dim)
        self.win_x = torch.zeros(n, c.history_window, c.command_dim)
        self.h = None

    def load_policy_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        """Atomic swap between episodes (or even mid-episode: act() takes the same lock)."""
        self.agent.load_policy_state_dict(sd)
        self.version = self.agent.fingerprint()

    @torch.no_grad()
    def act(self, states: np.ndarray, commands: np.ndarray) -> np.ndarray:
        s = torch.as_tensor(np.asarray(states), dtype=torch.float32).reshape(self.n, -1)
        x = torch.as_tensor(np.asarray(commands), dtype=torch.float32).reshape(self.n, -1)
        a = self.agent
        with a._lock:
            was_training = a.training
            if was_training:  # acting agents are in eval mode already: skip the module walk
                a.eval()
            try:
                if self.acts_on == "command":
                    cond = x
                elif self.acts_on == "trajectory_gru":
                    mu, _, self.h = a.traj_encoder(
                        s[:, None], x[:, None], torch.zeros(self.n, 1), self.h
                    )
                    cond = mu[:, 0]
                else:
                    self.win_s = torch.roll(self.win_s, -1, 1)
                    self.win_x = torch.roll(self.win_x, -1, 1)
                    self.win_s[:, -1], self.win_x[:, -1] = s, x
                    self.count += 1
                    W = self.cfg.history_window
                    mask = torch.arange(W)[None, :] >= (W - self.count.clamp(max=W))[:, None]
                    cond, _ = a.hist_encoder(self.win_s, self.win_x, mask)
                logits = a.policy(s, cond)
                if self.cfg.greedy:
                    act = logits.argmax(-1)
                else:
                    act = torch.multinomial(
                        torch.softmax(logits, -1), 1, generator=self.gen
                    ).squeeze(1)
            finally:
                if was_training:
                    a.train(True)
        return act.numpy().astype(np.int64)
