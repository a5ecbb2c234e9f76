"""Writing a live episode into the episode store: open its row, queue its steps, end it.

Crash safety: the row is opened (status "open") when the episode starts, every step is
appended as it happens (one small transaction per control tick, on the db thread: the
tick only queues it), and the end writes the last steps, the final reward, meta and status
in one transaction. After a kill -9 the server's start-up marks the episodes left open as
aborted (store.abort_open_episodes), keeping their steps: at most the step of the tick
being written is lost. The db thread is one FIFO thread, so a run's appends and its end
are written in the order they were queued.
"""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import Executor
from typing import Any

import numpy as np

from server.live.episode import EpisodeRun
from studies.store import EpisodeStore

log = logging.getLogger("orbit.server.session")


class EpisodeWriter:
    """The store side of one participant's live episodes (`open` and `end` run on the db
    thread; `queue_steps` on the event loop)."""

    def __init__(self, store: EpisodeStore, db_pool: Executor, owner: str, who: str) -> None:
        self.store = store
        self.db_pool = db_pool
        self.owner = owner
        """The server instance recording (the lease on open episodes)."""
        self.who = who
        """The participant's code, for the log."""

    def open(self, run: EpisodeRun, session_id: int, command_dim: int) -> int:
        """db thread: the episode's row, status "open", with the meta known at its start."""
        head = run.to_episode(False)
        return self.store.open_episode(
            session_id,
            run.domain_name,
            run.goal,
            int(np.asarray(run.state).shape[-1]),
            int(command_dim),
            interface_kind=head.meta["interface_kind"],
            interface_version=head.meta["interface_version"],
            seed=run.seed,
            meta={k: v for k, v in head.meta.items() if k not in ("started_at", "ended_at")},
            owner=self.owner,
        )

    def queue_steps(self, run: EpisodeRun) -> None:
        """Hand the steps not yet queued to the db thread (no wait: the control loop goes on)."""
        t0, t1 = run.steps_queued, run.length
        if run.episode_id is None or t1 <= t0:
            return
        run.steps_queued = t1
        rows = run.step_rows(t0, t1)

        def append() -> None:
            if run.steps_stored != t0:
                return  # an earlier append failed: the end writes everything from steps_stored
            try:
                self.store.append_steps(run.episode_id, t0, *rows)
                run.steps_stored = t1
            except Exception:  # the episode end retries these steps in its own transaction
                log.exception("could not append steps %d..%d of %s", t0, t1 - 1, self.who)

        try:
            asyncio.get_running_loop().run_in_executor(self.db_pool, append)
        except RuntimeError:  # the db pool is shut down (server stopping): the end writes them
            run.steps_queued = t0

    def end(self, run: EpisodeRun, episode: Any, session_id: int, status: str) -> int:
        """db thread: the episode's end, one transaction (or the whole episode when its row
        could not be opened)."""
        if run.episode_id is None:
            return self.store.add_episode(episode, session_id, status=status)
        # the steps of `episode`, even if a late tick added one
        t0, t1 = run.steps_stored, episode.length
        n = self.store.end_episode(
            run.episode_id,
            status,
            episode.success,
            t0=t0,
            tail=run.step_rows(t0, t1),
            meta=episode.meta,
            last_reward=float(episode.rewards[-1]) if t1 else None,
        )
        run.steps_stored = n
        return run.episode_id
