"""One participant's ORBIT policy: acting copy, fine-tuning copy, atomic swap, checkpoints.

Alg. 1 of the paper: after every online episode, n = m = 20 gradient steps (the
FineTuner in interface/orbit does them). Here that runs in a worker thread so the
event loop keeps serving frames. Two copies of the agent exist:

- the *acting* agent, whose interface drives the participant's episodes; and
- the *training* agent inside the FineTuner, which the worker updates.

When an update finishes with finite losses and finite weights, its policy weights are
staged; the next episode swaps them in (`OrbitAgent.load_policy_state_dict`, under the
agent's lock), so an episode is always driven by one policy and the swap is atomic. A
failed or NaN update is logged, the acting policy keeps the last good weights, and the
fine-tuner is rebuilt from them without the offending episode (otherwise that episode
would stay in its online buffer and poison every later update).

After every good update the training agent is checkpointed (atomic file replace) to the
participant's own path, so a server restart resumes from the newest fine-tuned policy.
"""

from __future__ import annotations

import asyncio
import copy
import logging
import math
import time
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interface.dataset import Episode, TrajectoryDataset

log = logging.getLogger("orbit.server.finetune")


@dataclass
class UpdateRecord:
    """What one fine-tuning update did (kept for the experimenter page and the logs)."""

    index: int
    ok: bool
    seconds: float
    losses: dict[str, float] = field(default_factory=dict)
    error: str = ""


def _finite_losses(losses: dict[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in (losses or {}).items():
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            continue
    return out


def _weights_finite(agent: Any) -> bool:
    import torch

    with torch.no_grad():
        return all(bool(torch.isfinite(p).all()) for p in agent.state_dict().values() if p.is_floating_point())


def _copy_state(agent: Any) -> dict:
    return {k: v.detach().clone() for k, v in agent.state_dict().items()}


def _episode_finite(episode: Episode) -> bool:
    return all(bool(np.all(np.isfinite(getattr(episode, k)))) for k in ("states", "next_states", "commands", "rewards"))


class ParticipantPolicy:
    """The ORBIT policy one participant uses in orbit phases, fine-tuned between episodes."""

    def __init__(
        self,
        base_checkpoint: Path,
        participant_checkpoint: Path,
        offline_data: TrajectoryDataset | None,
        finetune: bool,
        executor: Executor,
        online_history: list[Episode] | None = None,
    ) -> None:
        from interface.orbit.agent import OrbitAgent

        self.participant_checkpoint = Path(participant_checkpoint)
        resumed = self.participant_checkpoint.is_file()
        self._base = OrbitAgent.load(base_checkpoint)
        self.acting = OrbitAgent.load(self.participant_checkpoint) if resumed else copy.deepcopy(self._base)
        self.resumed_from = str(self.participant_checkpoint) if resumed else None
        self.interface = self.acting.as_interface()
        self.updates_done = int(self.acting.meta.get("finetune_updates", 0)) if resumed else 0
        self.history: list[UpdateRecord] = []
        self._executor = executor
        self._offline = offline_data
        self._online: list[Episode] = [e for e in (online_history or []) if e.length and _episode_finite(e)]
        """Episodes the fine-tuner has trained on (a restart rebuilds the buffer from the store)."""
        self._staged: dict | None = None
        self._chain: asyncio.Future | None = None
        self.finetuner = None
        if finetune:
            if offline_data is None:
                raise ValueError("fine-tuning needs the offline dataset (protocol.offline_study or --offline-npz)")
            self._last_good = _copy_state(self.acting)
            self.finetuner = self._new_finetuner(self._last_good)

    def _new_finetuner(self, state: dict) -> Any:
        """A FineTuner anchored on the *pretrained* agent (its frozen e_phi is the trust region's
        reference, Alg. 1), carrying the weights `state` and the online buffer `self._online`.

        Used at start (state = pretrained or the participant's checkpoint) and after a failed
        update: rebuilding drops the offending episode from the online buffer and the optimiser
        moments that may hold its NaN, through the FineTuner's public API only.
        """
        from interface.orbit.finetune import FineTuner

        ft = FineTuner(self._base, self._offline, self._base.cfg)
        ft.agent.load_state_dict(state)
        # FineTuner has no "add without training" call; an update with zero steps adds the
        # episode to its online buffer and changes no weight.
        for ep in self._online:
            ft.update(ep, n_steps=0, m_steps=0)
        return ft

    # ---- used by the live session -----------------------------------------------------
    def interface_for_next_episode(self) -> Any:
        """The interface for the next episode, with the newest finished update swapped in."""
        staged, self._staged = self._staged, None
        if staged is not None:
            self.interface.load_policy_state_dict(staged)
        return self.interface

    @property
    def version(self) -> str:
        return str(getattr(self.interface, "version", ""))

    @property
    def busy(self) -> bool:
        return self._chain is not None and not self._chain.done()

    def submit(self, episode: Episode) -> asyncio.Future | None:
        """Queue one update on `episode` after any running one; returns its future."""
        if self.finetuner is None:
            return None
        loop = asyncio.get_running_loop()
        prev = self._chain

        async def run() -> UpdateRecord:
            if prev is not None:
                await asyncio.shield(prev)
            return await loop.run_in_executor(self._executor, self._update_blocking, episode)

        self._chain = asyncio.ensure_future(run())
        return self._chain

    async def drain(self) -> None:
        if self._chain is not None:
            await asyncio.shield(self._chain)

    # ---- worker thread ----------------------------------------------------------------
    def _update_blocking(self, episode: Episode) -> UpdateRecord:
        assert self.finetuner is not None
        index = self.updates_done + 1
        t0 = time.perf_counter()
        agent = self.finetuner.agent
        try:
            if not _episode_finite(episode):
                raise FloatingPointError("non-finite values in the episode (states/commands/rewards)")
            losses = _finite_losses(self.finetuner.update(episode))
            bad = [k for k, v in losses.items() if not math.isfinite(v)]
            if bad:
                raise FloatingPointError(f"non-finite losses: {', '.join(bad)}")
            if not _weights_finite(agent):
                raise FloatingPointError("non-finite weights after the update")
        except Exception as e:
            # Keep the last good policy: stage nothing, and rebuild the fine-tuner from the last
            # good weights without this episode (it stays in the store, like every episode).
            try:
                self.finetuner = self._new_finetuner(self._last_good)
            except Exception as e2:  # pragma: no cover - rebuilding from good weights
                log.error("could not rebuild the fine-tuner: %s", e2)
            rec = UpdateRecord(index, False, time.perf_counter() - t0, error=f"{type(e).__name__}: {e}")
            log.warning("fine-tuning update %d failed, keeping the last good policy: %s", index, rec.error)
            self.history.append(rec)
            return rec
        sd = self.finetuner.policy_state_dict()
        self._online.append(episode)
        self._last_good = _copy_state(agent)
        self.updates_done = index
        agent.meta = {**agent.meta, "finetune_updates": index}
        try:
            agent.save(self.participant_checkpoint)
        except Exception as e:  # the update still counts; the next one tries to save again
            log.error("could not checkpoint %s: %s", self.participant_checkpoint, e)
        self._staged = sd
        rec = UpdateRecord(index, True, time.perf_counter() - t0, losses)
        self.history.append(rec)
        return rec
