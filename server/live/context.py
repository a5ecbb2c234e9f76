"""Shared machinery of all live sessions: settings, store, thread pools, gaze pipelines.

Thread pools, and what runs where (the event loop itself only moves messages):

- ``frames``   (settings.frame_workers threads): JPEG decode + gaze featurisation;
- ``control``  (1 thread): interface.act + environment step of every control tick;
- ``db``       (1 thread): store reads/writes (serialised: SQLite has one writer anyway);
- ``finetune`` (settings.finetune_workers threads): waiting on ORBIT fine-tuning updates
  (done in a separate nice'd process by default, see server/live/finetune.py) and loading
  policies.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from server.live.finetune import OfflineSource, ProcessWorker, ThreadWorker
from server.live.frames import PipelineFactory
from server.live.records import StudyRecords
from server.settings import Settings
from studies.store import EpisodeStore

log = logging.getLogger("orbit.server")
T = TypeVar("T")


class LiveContext:
    """Everything sessions share. Built by `create_app`, closed on shutdown."""

    def __init__(
        self, settings: Settings, pipeline_factory: Callable[[], Any] | None = None
    ) -> None:
        self.settings = settings
        self.instance_id: str = getattr(settings, "instance_id", None) or (
            f"{socket.gethostname()}:{settings.port}"
        )
        """Owner name of the episodes this server records (store.open_episode owner)."""
        self.store = EpisodeStore(settings.db_url)
        self.records = StudyRecords(self.store)
        self._centered_cache: dict[tuple[str, int], tuple[bool, tuple[str, ...] | None]] = {}
        # With gaze worker processes the frame threads only wait on them: two per worker, so
        # that no worker idles while every thread waits on another (results/server/README.md)
        self.frame_threads = max(
            settings.frame_workers, 2 * getattr(settings, "frame_processes", 0)
        )
        """Threads of `frames_pool` (settings.frame_workers, or two per gaze worker process)."""
        self.frames_pool = ThreadPoolExecutor(self.frame_threads, thread_name_prefix="orbit-frames")
        self.control_pool = ThreadPoolExecutor(1, thread_name_prefix="orbit-control")
        self.db_pool = ThreadPoolExecutor(1, thread_name_prefix="orbit-db")
        self.finetune_pool = ThreadPoolExecutor(
            settings.finetune_workers, thread_name_prefix="orbit-finetune"
        )
        self.export_pool = ThreadPoolExecutor(1, thread_name_prefix="orbit-export")
        """Study exports: their own thread (and so their own store connections), never the db
        thread the live sessions' step writes go through."""
        self.export_busy = False
        """One export at a time (checked and set on the event loop)."""
        self.pipelines = PipelineFactory(
            settings.featurizer,
            pipeline_factory,
            max_pixels=getattr(settings, "max_frame_pixels", None),
            processes=getattr(settings, "frame_processes", 0),
        )
        self.finetune_worker = (
            ProcessWorker(settings.finetune_priority)
            if settings.finetune_process
            else ThreadWorker()
        )
        self.live_feed: Any = None
        """The viser monitor's LiveFeed when `orbit serve --monitor-port` runs one (else None):
        sessions push every live state into it."""
        self.study_checkpoints: dict[int, Path] = {}
        """study id -> checkpoint set by a finished pretraining job (overrides settings.ckpt)."""

    async def db(self, fn: Callable[..., T], *args: Any) -> T:
        """Run a blocking store call on the db thread."""
        return await asyncio.get_running_loop().run_in_executor(self.db_pool, fn, *args)

    def participant_dir(self, study_id: int, code: str) -> Path:
        return self.settings.runs_dir / f"study-{study_id}" / f"participant-{code}"

    def base_checkpoint(self, study_id: int) -> Path:
        ck = self.study_checkpoints.get(study_id) or self.settings.ckpt
        if ck is None:
            default = self.settings.runs_dir / f"study-{study_id}" / "pretrained.pt"
            if default.is_file():
                return default
            raise FileNotFoundError(
                "no ORBIT checkpoint for this study: start the server with --ckpt PATH or run "
                "pretraining from the experimenter page first"
            )
        return Path(ck)

    def pretraining_info(self, study_id: int) -> dict | None:
        """What the study's pretraining job wrote beside its checkpoint (source study, episodes,
        scale), or None when the checkpoint came from elsewhere (--ckpt) or does not exist."""
        path = self.settings.runs_dir / f"study-{study_id}" / "pretrained.json"
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    def offline_study(self, study_id: int, protocol_offline_study: str | None) -> str | None:
        """The study whose episodes are the offline half of the fine-tuning batches: the one
        the protocol names if this database has it, else the one the study's policy was
        pretrained on from the experimenter page (any name)."""
        if protocol_offline_study and self.records.study_by_name(protocol_offline_study):
            return protocol_offline_study
        info = self.pretraining_info(study_id)
        if info and info.get("source_study"):
            return str(info["source_study"])
        return protocol_offline_study

    def policy_problem(self, study_id: int, protocol: Any) -> str | None:
        """Blocking: why orbit phases of this study cannot run now (said to the experimenter;
        the participant only sees "please wait"), or None when they can."""
        if not any(p.interface == "orbit" for p in protocol.phases):
            return None
        try:
            self.base_checkpoint(study_id)
        except FileNotFoundError:
            return (
                "no ORBIT checkpoint for this study yet: run pretraining from the experimenter "
                "page (or start the server with --ckpt PATH)"
            )
        finetune = any(p.interface == "orbit" and p.finetune for p in protocol.phases)
        offline = self.offline_study(study_id, protocol.offline_study)
        source = self.offline_source(offline) if finetune else None
        if finetune and source is None:
            return (
                "fine-tuning needs offline data: pretrain from a study in this database, "
                "or start the server with --offline-npz PATH"
            )
        if source is not None and source.npz and self.checkpoint_centered(study_id):
            return (
                "the study's ORBIT checkpoint acts on gaze centred on each calibration, and "
                "its fine-tuning data is an .npz, which carries no calibrations: fine-tune from "
                "a study in this database (protocol.offline_study)"
            )
        targets = self.checkpoint_center_targets(study_id)
        if targets is not None and set(targets) != set(protocol.calibration.directions):
            return (
                "the study's ORBIT checkpoint reads gaze relative to calibrations over the "
                f"targets {', '.join(targets)}, and this protocol calibrates on "
                f"{', '.join(protocol.calibration.directions)}: a centre over other targets is "
                "another point. Calibrate on the same targets, or pretrain from a study that did"
            )
        return None

    def _checkpoint_centering(self, study_id: int) -> tuple[bool, tuple[str, ...] | None]:
        """Blocking: (centred?, the targets its centres were taken over) of the study's base
        checkpoint, read once per version of the file. A missing or unreadable one reads as
        (False, None), not cached: loading the policy reports it to the experimenter
        (PolicyLoader)."""
        from interface.orbit.agent import CheckpointError, OrbitAgent

        path = self.base_checkpoint(study_id)
        try:
            key = (str(path), path.stat().st_mtime_ns)
            if key not in self._centered_cache:
                from interface.centering import center_targets, is_centered

                cfg = OrbitAgent.load(path).cfg
                self._centered_cache[key] = (is_centered(cfg), center_targets(cfg))
        except (CheckpointError, OSError):
            return False, None
        return self._centered_cache[key]

    def checkpoint_centered(self, study_id: int) -> bool:
        """Blocking: whether the study's base checkpoint acts on centred gaze."""
        return self._checkpoint_centering(study_id)[0]

    def checkpoint_center_targets(self, study_id: int) -> tuple[str, ...] | None:
        """Blocking: the calibration targets a centred base checkpoint's centres were taken
        over; None when it is not centred or did not record them."""
        centred, targets = self._checkpoint_centering(study_id)
        return targets if centred else None

    def offline_source(self, study_name: str | None) -> OfflineSource | None:
        """Where the fine-tuning worker finds the offline data for 50/50 batches: the named
        study's complete episodes in this store, else settings.offline_npz."""
        if study_name and self.records.study_by_name(study_name) is not None:
            return OfflineSource(db_url=self.store.url, study=study_name)
        if self.settings.offline_npz is not None:
            return OfflineSource(npz=str(self.settings.offline_npz))
        return None

    def close(self) -> None:
        # the gaze workers first: a frame thread waiting on one then fails at once (at most
        # gaze_processes.REPLY_TIMEOUT_S for one hung) instead of holding the pool's shutdown
        self.pipelines.close()
        pools = (self.frames_pool, self.control_pool, self.finetune_pool, self.export_pool)
        for pool in (*pools, self.db_pool):
            pool.shutdown(wait=True, cancel_futures=True)
        self.finetune_worker.close()
        self.store.close()
