"""A participant's ORBIT policy for the orbit phases: where it comes from and why it may not.

The participant acts with their own copy of the study's pretrained checkpoint, resumed from
their last fine-tuned checkpoint if they have one, and (when a phase fine-tunes) with the
offline data and their stored ORBIT episodes loaded into the fine-tune worker. A load that
failed is remembered with the checkpoint files' stamp: the session waits for the
experimenter until those files change.
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np

from gaze.featurizers import FEATURE_DIM
from interface.orbit.guard import GuardConfig
from server.live.context import LiveContext
from server.live.finetune import ParticipantPolicy
from server.live.records import ParticipantRef
from studies.protocol import Block, Protocol


class PolicyLoader:
    """Makes `ParticipantPolicy`s for one participant (blocking methods: call from a thread)."""

    def __init__(
        self, ctx: LiveContext, ref: ParticipantRef, protocol: Protocol, plan: list[Block]
    ) -> None:
        self.ctx, self.ref, self.protocol, self.plan = ctx, ref, protocol, plan
        self.error: tuple[str, tuple] | None = None
        """(message, checkpoint files' stamp) of the last failed load."""

    def checkpoint_stamp(self) -> tuple:
        """The policy files' (path, mtime) pairs: a new pretraining run or a replaced
        checkpoint changes it, which is when a failed load is worth trying again."""
        out = []
        paths = [self.ctx.participant_dir(self.ref.study_id, self.ref.code) / "orbit_latest.pt"]
        with contextlib.suppress(FileNotFoundError):
            paths.append(self.ctx.base_checkpoint(self.ref.study_id))
        for p in paths:
            try:
                out.append((str(p), p.stat().st_mtime_ns))
            except OSError:
                out.append((str(p), None))
        return tuple(out)

    def blocker(self) -> str | None:
        """db thread: why the ORBIT policy cannot be used now, or None."""
        if self.error is not None:
            if self.error[1] == self.checkpoint_stamp():
                return self.error[0]
            self.error = None
        return self.ctx.policy_problem(self.ref.study_id, self.protocol)

    def failed(self, message: str, stamp: tuple) -> None:
        """A load failed with `message` while the checkpoint files had `stamp`."""
        self.error = (message, stamp)

    def load(self, block: Block) -> ParticipantPolicy:
        """Blocking: the participant's own ORBIT copy (resumed from their checkpoint if any)."""
        finetune = any(b.phase.interface == "orbit" and b.phase.finetune for b in self.plan)
        offline = (
            self.ctx.offline_source(
                self.ctx.offline_study(self.ref.study_id, self.protocol.offline_study)
            )
            if finetune
            else None
        )
        # The protocol's domain: a resumed lander or pushing participant keeps their history.
        online = (
            self.ctx.records.orbit_history(self.ref.participant_id, self.protocol.domain)
            if finetune
            else []
        )
        policy = ParticipantPolicy(
            base_checkpoint=self.ctx.base_checkpoint(self.ref.study_id),
            participant_checkpoint=self.ctx.participant_dir(self.ref.study_id, self.ref.code)
            / "orbit_latest.pt",
            offline=offline,
            finetune=finetune,
            executor=self.ctx.finetune_pool,
            online_history=online,
            worker=self.ctx.finetune_worker,
            key=f"study-{self.ref.study_id}/participant-{self.ref.code}",
            # live: fine-tune from the first episode, as Alg. 1 (a study phase may be shorter
            # than the 40 untuned episodes of the default record); the rest is the default rule
            guard=GuardConfig(start_record="online") if self.ctx.settings.finetune_guard else None,
            centering=self.ctx.records.centered_episodes,
        )
        self.warm_up(policy.interface)
        return policy

    def warm_up(self, iface: Any) -> None:
        """Blocking: one throwaway act() here, in the loading thread, so that the first control
        tick (on the event loop) does not pay torch's first-call set-up (lazy kernels, JIT
        caches) while frames and pings wait. The sampling generator is put back, so the
        episode's actions are the same as without it."""
        from interface.domains import make_domain

        gen = getattr(iface, "gen", None)
        saved = gen.get_state() if gen is not None else None
        try:
            state = np.asarray(make_domain(self.protocol.domain).reset(np.random.default_rng(0)))
            iface.reset(1)
            iface.act(state[None].astype(np.float32), np.zeros((1, FEATURE_DIM), np.float32))
        finally:
            if saved is not None:
                gen.set_state(saved)
            iface.reset(1)
