"""One participant's ORBIT policy: acting copy, fine-tuning copy, atomic swap, checkpoints.

Alg. 1 of the paper: after every online episode, n = m = 20 gradient steps (the
FineTuner in interface/orbit does them). Two copies of the agent exist:

- the *acting* agent, in the server process, whose interface drives the episodes; and
- the *training* agent inside the FineTuner, in a fine-tuning worker.

The worker is by default a separate, `nice`d process (`ProcessWorker`): gradient steps
are many small torch ops that hold the GIL between them, and in a thread beside the
frame loop they made the frame p95 several times worse on 2 cores (benchmarks/
bench_server.py); a process shares no GIL and yields the CPU to the live loop. An
in-process thread worker (`ThreadWorker`) does the same work for tests and tools.

When an update finishes with finite losses and finite weights, its policy weights come
back and are staged; the next episode swaps them in (`OrbitAgent.load_policy_state_dict`,
under the agent's lock), so an episode is always driven by one policy and the swap is
atomic. A failed or NaN update is logged, the acting policy keeps the last good weights,
and the fine-tuner is rebuilt from them without the offending episode (otherwise that
episode would stay in its online buffer and poison every later update).

After every good update the training agent is checkpointed (atomic file replace) to the
participant's own path, so a server restart resumes from the newest fine-tuned policy
(the FineTuner is anchored on the pretrained agent again, and its online buffer is
rebuilt from the episodes in the store).

With a guard (interface/orbit/guard.py, on by default: `Settings.finetune_guard`), the
FineTuner keeps the last policy that did well and swaps back to it when online success falls
clearly below it; the update's result then carries the event (the session logs it to the
store's `policy_events` and shows it to the experimenter), and the staged weights are the
champion's. The guard's state (champion included) is saved beside the participant's
checkpoint (`<name>_guard.pt`) after every update, so a restart keeps it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interface.centering import is_centered
from interface.dataset import Episode, TrajectoryDataset
from interface.orbit.guard import GuardConfig, PolicyGuard

log = logging.getLogger("orbit.server.finetune")


@dataclass
class UpdateRecord:
    """What one fine-tuning update did (kept for the experimenter page and the logs)."""

    index: int
    ok: bool
    seconds: float
    losses: dict[str, float] = field(default_factory=dict)
    error: str = ""
    guard_event: dict | None = None
    """The guard's swap back / freeze at this update (GuardEvent.to_dict()), if any."""
    guard: dict | None = None
    """PolicyGuard.status() after this update (None without a guard)."""


@dataclass(frozen=True)
class OfflineSource:
    """Where a worker gets the offline dataset: given directly, or loaded by the worker itself
    (a study's episodes from the store, or an .npz), so 100 MB never cross a pipe."""

    dataset: TrajectoryDataset | None = None
    db_url: str | None = None
    study: str | None = None
    npz: str | None = None
    centered: bool = False
    """Centre every episode's commands on its own calibration (a centred policy's offline data,
    interface/centering.py); only a study in the store carries the calibrations to do it."""

    def load(self) -> TrajectoryDataset:
        if self.centered and not (self.db_url and self.study):
            raise ValueError(
                "the policy acts on centred gaze, so its offline data must be a study in the "
                "store (protocol.offline_study): an .npz or in-memory dataset carries no "
                "calibrations to centre on"
            )
        if self.dataset is not None:
            return self.dataset
        if self.npz:
            return TrajectoryDataset.load_npz(self.npz)
        if self.db_url and self.study:
            from server.live.records import StudyRecords
            from studies.store import EpisodeStore

            with EpisodeStore(self.db_url) as store:
                rec = StudyRecords(store)
                study = rec.study_by_name(self.study)
                if study is None:
                    raise LookupError(f"offline study {self.study!r} is not in {store.display_url}")
                sids = [
                    s["session_id"]
                    for p in rec.participants(study["id"])
                    for s in rec.session_summaries(p.participant_id)
                ]
                data = store.load_dataset("nav", session_ids=sids)
                return rec.centered_dataset(data) if self.centered else data
        raise ValueError(
            "fine-tuning needs the offline dataset (protocol.offline_study or --offline-npz)"
        )


def load_resumable(participant_checkpoint: Path, base_checkpoint: str | Path) -> tuple[Any, bool]:
    """(agent, resumed): the participant's own checkpoint if it is there and readable, else
    the base one. An unreadable participant checkpoint (a torn write on an old version, a disk
    error) is logged and skipped, not raised: it would block every later start. One that
    disagrees with the base on centred commands (the base was replaced by one pretrained the
    other way) is refused (ValueError): its weights read a different input."""
    from interface.orbit.agent import OrbitAgent

    base = OrbitAgent.load(base_checkpoint)
    if participant_checkpoint.is_file():
        try:
            own = OrbitAgent.load(participant_checkpoint)
        except Exception as e:
            log.warning(
                "participant checkpoint %s is unreadable (%s); starting from the base "
                "checkpoint %s",
                participant_checkpoint,
                e,
                base_checkpoint,
            )
        else:
            if is_centered(own.cfg) != is_centered(base.cfg):
                raise ValueError(
                    f"{participant_checkpoint} was fine-tuned on "
                    f"{'centred' if is_centered(own.cfg) else 'raw'} gaze, but the base "
                    f"checkpoint {base_checkpoint} acts on "
                    f"{'centred' if is_centered(base.cfg) else 'raw'} gaze; move the "
                    "participant's checkpoint aside to start them from the new base"
                )
            return own, True
    return base, False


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
        return all(
            bool(torch.isfinite(p).all())
            for p in agent.state_dict().values()
            if p.is_floating_point()
        )


def _copy_state(agent: Any) -> dict:
    return {k: v.detach().clone() for k, v in agent.state_dict().items()}


def _episode_finite(episode: Episode) -> bool:
    return all(
        bool(np.all(np.isfinite(getattr(episode, k))))
        for k in ("states", "next_states", "commands", "rewards")
    )


# ---------------------------------------------------------------------------------- training side
class TrainerCore:
    """The fine-tuning half of one participant's policy (lives in a worker)."""

    def __init__(
        self,
        base_checkpoint: str | Path,
        participant_checkpoint: str | Path,
        offline: TrajectoryDataset,
        online_history: list[Episode] | None = None,
        guard: GuardConfig | None = None,
    ) -> None:
        import torch

        from interface.orbit.agent import OrbitAgent

        self.participant_checkpoint = Path(participant_checkpoint)
        self.guard_path = self.participant_checkpoint.with_name(
            self.participant_checkpoint.stem + "_guard.pt"
        )
        self._guard_cfg = guard
        self._base = OrbitAgent.load(base_checkpoint)
        start, resumed = load_resumable(self.participant_checkpoint, base_checkpoint)
        self.updates_done = int(start.meta.get("finetune_updates", 0)) if resumed else 0
        self._offline = offline
        self._online: list[Episode] = [
            e for e in (online_history or []) if e.length and _episode_finite(e)
        ]
        """Episodes the fine-tuner has trained on (a restart rebuilds the buffer from the store)."""
        self._last_good = _copy_state(start)
        saved_guard = None
        if guard is not None and resumed and self.guard_path.is_file():
            saved_guard = PolicyGuard.from_state_dict(
                torch.load(self.guard_path, map_location="cpu", weights_only=True)
            )
            saved_guard.cfg = guard  # the server's current rule, the kept record
        self.finetuner = self._new_finetuner(self._last_good, saved_guard)

    def _new_finetuner(self, state: dict, guard: PolicyGuard | None = None) -> Any:
        """A FineTuner anchored on the *pretrained* agent (its frozen e_phi is the trust region's
        reference, Alg. 1), carrying the weights `state` and the online buffer `self._online`.

        Used at start (state = pretrained or the participant's checkpoint) and after a failed
        update: rebuilding drops the offending episode from the online buffer and the optimiser
        moments that may hold its NaN, through the FineTuner's public API only. `guard`: the
        guard state to carry on with (a fresh one when None and the server guards).
        """
        from interface.orbit.finetune import FineTuner

        ft = FineTuner(self._base, self._offline, self._base.cfg, guard=self._guard_cfg)
        ft.agent.load_state_dict(state)
        if guard is not None:
            ft.guard = guard
        # FineTuner has no "add without training" call; an update with zero steps adds the
        # episode to its online buffer and changes no weight.
        for ep in self._online:
            ft.update(ep, n_steps=0, m_steps=0)
        return ft

    @property
    def n_online(self) -> int:
        return len(self.finetuner.online_episodes)

    def update(self, episode: Episode) -> dict[str, Any]:
        """One Alg. 1 update. Returns {ok, index, seconds, losses, error, policy_state_dict}."""
        index = self.updates_done + 1
        t0 = time.perf_counter()
        agent = self.finetuner.agent
        try:
            if not _episode_finite(episode):
                raise FloatingPointError(
                    "non-finite values in the episode (states/commands/rewards)"
                )
            losses = _finite_losses(self.finetuner.update(episode))
            bad = [k for k, v in losses.items() if not math.isfinite(v)]
            if bad:
                raise FloatingPointError(f"non-finite losses: {', '.join(bad)}")
            if not _weights_finite(agent):
                raise FloatingPointError("non-finite weights after the update")
        except Exception as e:
            # Keep the last good policy: send nothing back, and rebuild the fine-tuner from the
            # last good weights without this episode (it stays in the store, like every episode).
            error = f"{type(e).__name__}: {e}"
            try:
                self.finetuner = self._new_finetuner(self._last_good, self.finetuner.guard)
            except Exception as e2:  # pragma: no cover - rebuilding from good weights
                error += f"; rebuilding the fine-tuner failed too: {e2}"
            log.warning(
                "fine-tuning update %d failed, keeping the last good policy: %s", index, error
            )
            return {
                "ok": False,
                "index": index,
                "seconds": time.perf_counter() - t0,
                "losses": {},
                "error": error,
                "policy_state_dict": None,
                "guard_event": None,
                "guard": self.guard_status(),
            }
        sd = self.finetuner.policy_state_dict()
        event = self.finetuner.last_guard_event
        self._online.append(episode)
        self._last_good = _copy_state(agent)
        self.updates_done = index
        agent.meta = {**agent.meta, "finetune_updates": index}
        try:
            agent.save(self.participant_checkpoint)
        except Exception as e:  # the update still counts; the next one tries to save again
            log.error("could not checkpoint %s: %s", self.participant_checkpoint, e)
        self._save_guard()
        if event is not None:
            log.warning("fine-tuning guard: %s at online episode %d", event.kind, event.episode)
        return {
            "ok": True,
            "index": index,
            "seconds": time.perf_counter() - t0,
            "losses": losses,
            "error": "",
            "policy_state_dict": sd,
            "guard_event": event.to_dict() if event is not None else None,
            "guard": self.guard_status(),
        }

    def guard_status(self) -> dict | None:
        guard = self.finetuner.guard
        return guard.status() if guard is not None else None

    def _save_guard(self) -> None:
        """The guard's state beside the participant's checkpoint (atomic replace)."""
        import torch

        guard = self.finetuner.guard
        if guard is None:
            return
        tmp = self.guard_path.with_suffix(".tmp")
        try:
            torch.save(guard.state_dict(), tmp)
            tmp.replace(self.guard_path)
        except Exception as e:  # like the checkpoint: the next update tries again
            log.error("could not save the guard state %s: %s", self.guard_path, e)


def _init_trainer(spec: dict[str, Any], offline_cache: dict) -> TrainerCore:
    source: OfflineSource = spec["offline"]
    key = (source.db_url, source.study, source.npz, id(source.dataset), source.centered)
    if key not in offline_cache:
        offline_cache[key] = source.load()
    return TrainerCore(
        spec["base_checkpoint"],
        spec["participant_checkpoint"],
        offline_cache[key],
        spec.get("online_history"),
        spec.get("guard"),
    )


class ThreadWorker:
    """Runs TrainerCores in the calling thread (the server calls it from its fine-tune pool)."""

    def __init__(self) -> None:
        self._trainers: dict[str, TrainerCore] = {}
        self._offline: dict = {}
        self._lock = threading.Lock()

    def init(self, key: str, spec: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            t = self._trainers[key] = _init_trainer(spec, self._offline)
            return {
                "updates_done": t.updates_done,
                "n_online": t.n_online,
                "guard": t.guard_status(),
            }

    def update(self, key: str, episode: Episode) -> dict[str, Any]:
        with self._lock:
            return self._trainers[key].update(episode)

    def close(self) -> None:
        self._trainers.clear()


def _lower_priority(policy: str) -> None:
    """Make this process yield the CPU to the live loop: SCHED_IDLE (runs only when a core is
    otherwise idle, preempted at once by any normal thread) or a nice value."""
    try:
        if policy == "idle" and hasattr(os, "sched_setscheduler"):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        else:
            os.nice(int(policy))
    except (OSError, ValueError):
        pass


def _worker_main(conn: Any, priority: str) -> None:
    """The fine-tuning process: serve init/update requests until 'close' or EOF."""
    _lower_priority(priority)

    from interface.threads import limit_threads

    limit_threads(1)
    worker = ThreadWorker()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        op = msg[0]
        if op == "close":
            return
        try:
            result = worker.init(msg[1], msg[2]) if op == "init" else worker.update(msg[1], msg[2])
            conn.send(("ok", result))
        except Exception as e:
            conn.send(("error", f"{type(e).__name__}: {e}"))


class ProcessWorker:
    """TrainerCores in one low-priority child process (spawned on first use); blocking calls,
    one at a time. `priority`: "idle" (SCHED_IDLE, default) or a nice value such as "10"."""

    def __init__(self, priority: str = "idle") -> None:
        self._priority = priority
        self._conn = None
        self._proc = None
        self._lock = threading.Lock()
        self._specs: dict[str, dict[str, Any]] = {}
        """key -> the init spec of each participant's trainer, with the episodes trained on
        since appended: a respawned worker (the old one was killed, e.g. by the OOM killer)
        re-initialises every trainer from these and the participant checkpoints."""
        self.respawns = 0

    def _spawn(self) -> None:
        ctx = mp.get_context("spawn")  # fork is unsafe in a threaded server
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker_main,
            args=(child, self._priority),
            daemon=True,
            name="orbit-finetune-worker",
        )
        self._proc.start()
        child.close()
        self._conn = parent

    def _send(self, msg: tuple) -> tuple[str, Any]:
        self._conn.send(msg)
        return self._conn.recv()

    def _ensure_alive(self) -> None:
        """Start the worker, or a fresh one after a death, with every known trainer inited."""
        if self._proc is not None and self._proc.is_alive():
            return
        respawn = self._proc is not None
        self._spawn()
        if respawn:
            self.respawns += 1
            log.warning(
                "fine-tuning worker restarted; re-initialising %d trainer(s)", len(self._specs)
            )
        for key, spec in self._specs.items():
            status, result = self._send(("init", key, spec))
            if status != "ok":
                log.error("re-initialising trainer %s failed: %s", key, result)

    def _call(self, *msg: Any) -> Any:
        with self._lock:
            for attempt in (1, 2):
                self._ensure_alive()
                try:
                    status, result = self._send(msg)
                    break
                except (EOFError, OSError) as e:
                    # It died (during this call or before it): start a fresh one with the
                    # trainers re-inited and try once more; a second death is an error.
                    if self._proc is not None:
                        if self._proc.is_alive():
                            self._proc.terminate()
                        self._proc.join(5)
                    if attempt == 2:
                        self._proc = None
                        raise RuntimeError(f"the fine-tuning worker process died ({e})") from e
        if status != "ok":
            raise RuntimeError(result)
        return result

    def init(self, key: str, spec: dict[str, Any]) -> dict[str, Any]:
        spec = {**spec, "online_history": list(spec.get("online_history") or [])}
        result = self._call("init", key, spec)
        with self._lock:
            self._specs[key] = spec
        return result

    def update(self, key: str, episode: Episode) -> dict[str, Any]:
        result = self._call("update", key, episode)
        if result.get("ok"):
            with self._lock:  # a respawn rebuilds the online buffer with this episode too
                spec = self._specs.get(key)
                if spec is not None:
                    spec["online_history"].append(episode)
        return result

    def close(self) -> None:
        with self._lock:
            if self._proc is not None and self._proc.is_alive():
                try:
                    self._conn.send(("close",))
                except OSError:
                    pass
                self._proc.join(5)
                if self._proc.is_alive():
                    self._proc.terminate()
            self._proc = None


# ---------------------------------------------------------------------------------- acting side
class ParticipantPolicy:
    """The ORBIT policy one participant uses in orbit phases, fine-tuned between episodes.

    Blocking constructor (loads checkpoints; the worker loads the offline data): call it
    from a thread.
    """

    def __init__(
        self,
        base_checkpoint: Path,
        participant_checkpoint: Path,
        offline: OfflineSource | TrajectoryDataset | None,
        finetune: bool,
        executor: Executor,
        online_history: list[Episode] | None = None,
        worker: ThreadWorker | ProcessWorker | None = None,
        key: str | None = None,
        guard: GuardConfig | None = None,
        centering: Callable[[list[Episode]], list[Episode]] | None = None,
    ) -> None:
        """guard: the fine-tuning guard's rule (None: fine-tune unguarded). centering: centres
        stored episodes on their calibrations (StudyRecords.centered_episodes), needed to
        fine-tune a policy pretrained on centred gaze."""
        self.participant_checkpoint = Path(participant_checkpoint)
        self.acting, resumed = load_resumable(self.participant_checkpoint, base_checkpoint)
        self.centered = is_centered(self.acting.cfg)
        """The policy acts on gaze centred on the participant's calibration (the session wraps
        its interface in a CenteredInterface and gives the fine-tuner centred episodes)."""
        self.resumed_from = str(self.participant_checkpoint) if resumed else None
        self.interface = self.acting.as_interface()
        self.updates_done = int(self.acting.meta.get("finetune_updates", 0)) if resumed else 0
        self.history: list[UpdateRecord] = []
        self._executor = executor
        self._staged: dict | None = None
        self._chain: asyncio.Future | None = None
        self.worker = None
        self.key = key or str(self.participant_checkpoint)
        self.guard: dict | None = None
        """The fine-tuning guard's latest status (PolicyGuard.status()), None without one."""
        if finetune:
            if offline is None:
                raise ValueError(
                    "fine-tuning needs the offline dataset (protocol.offline_study or "
                    "--offline-npz)"
                )
            if isinstance(offline, TrajectoryDataset):
                offline = OfflineSource(dataset=offline)
            if self.centered:
                if centering is None:
                    raise ValueError(
                        f"{base_checkpoint} acts on centred gaze, and nothing was given to "
                        "centre the participant's stored episodes with"
                    )
                online_history = centering(list(online_history or []))
                offline = dataclasses.replace(offline, centered=True)
            self.worker = worker or ThreadWorker()
            info = self.worker.init(
                self.key,
                {
                    "base_checkpoint": str(base_checkpoint),
                    "participant_checkpoint": str(self.participant_checkpoint),
                    "offline": offline,
                    "online_history": list(online_history or []),
                    "guard": guard,
                },
            )
            self.n_online = int(info["n_online"])
            self.guard = info.get("guard")

    @property
    def finetune(self) -> bool:
        return self.worker is not None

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
        """Queue one update on `episode` after any running one; returns its future
        (UpdateRecord)."""
        if self.worker is None:
            return None
        loop = asyncio.get_running_loop()
        prev = self._chain

        async def run() -> UpdateRecord:
            if prev is not None:
                await asyncio.shield(prev)
            try:
                res = await loop.run_in_executor(
                    self._executor, self.worker.update, self.key, episode
                )
            except Exception as e:  # the worker itself failed (e.g. its process died)
                res = {
                    "ok": False,
                    "index": self.updates_done + 1,
                    "seconds": 0.0,
                    "losses": {},
                    "error": f"{type(e).__name__}: {e}",
                    "policy_state_dict": None,
                }
            rec = UpdateRecord(
                int(res["index"]),
                bool(res["ok"]),
                float(res["seconds"]),
                dict(res["losses"]),
                str(res["error"]),
                res.get("guard_event"),
                res.get("guard"),
            )
            if rec.guard is not None:
                self.guard = rec.guard
            if rec.ok:
                self._staged = res["policy_state_dict"]
                self.updates_done = rec.index
            self.history.append(rec)
            return rec

        self._chain = asyncio.ensure_future(run())
        return self._chain

    async def drain(self) -> None:
        if self._chain is not None:
            await asyncio.shield(self._chain)
