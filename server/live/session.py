"""One participant's live session: the protocol walk, frames, calibration, episodes.

A `LiveSession` exists per registered participant while the server runs; a WebSocket
connection attaches to it (`run`). Where the participant stands in the protocol is
never kept only in memory: `refresh` rebuilds it from the store (which blocks have
sessions, how many complete episodes, calibrations and survey answers each has), so a
reconnecting link, or a restarted server, resumes at the right place. An episode that
is interrupted (disconnect, server stop) is stored as aborted and run again.

The seams: writing an episode into the store (open, queue steps, end) is
server/live/episode_writer.py, with its crash-safety notes; making the participant's ORBIT
policy (and remembering why it failed) is server/live/policy_loader.py; a survey is checked
against the protocol's own survey spec (`SurveySpec.answers`); both clock paths (the fixed
rate control loop, and the client's ticks in deterministic replay) run one guarded tick.

Concurrency: the receive loop never waits for a frame to be featurised (it hands the
frame to the FrameIntake and goes back to reading), the control loop ticks at a fixed
rate on the newest features, and all messages to the browser go through one sender
task (a WebSocket must not be written from two tasks at once).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from starlette.websockets import WebSocket, WebSocketDisconnect

from gaze.featurizers import FEATURE_DIM
from interface.centering import CenteredInterface, centered_episode
from interface.dataset import Episode
from interface.directional import DirectionalInterface, GazeEstimator
from server.live.calibration import TARGET_LABELS, CalibrationRun
from server.live.context import LiveContext
from server.live.episode import EpisodeRun
from server.live.episode_writer import EpisodeWriter
from server.live.finetune import ParticipantPolicy, UpdateRecord
from server.live.frames import FrameIntake, FrameOutcome
from server.live.policy_loader import PolicyLoader
from server.live.protocol import (
    MAX_ECHO,
    BadMessage,
    Calibrate,
    Cancel,
    Clock,
    Hello,
    Ping,
    Reward,
    Start,
    Survey,
    Tick,
    parse_client_message,
    server_message,
)
from server.live.records import REJECTED_CALIBRATION, BlockProgress, ParticipantRef
from server.recording.clock import make_clock
from server.recording.recorder import open_recorder
from studies.protocol import Block, Protocol

log = logging.getLogger("orbit.server.session")

HELLO_REFRESH_S = 0.25
"""A hello re-reads the participant's position from the store at most this often."""

DROPPABLE = frozenset({"state", "frame_ack", "pong"})
"""Server messages that may be dropped when a browser's outgoing queue is full: the next one
supersedes them. Any other message on a full queue closes the connection (1008)."""


def welcome_calibration(spec: Any) -> dict[str, Any]:
    """The calibration settings the page gets. Fields added after protocol version 1 shipped
    (validation, min_accuracy, stall_timeout_s) only when they differ from their defaults, so
    recordings made by older servers still replay message for message."""
    out = spec.model_dump()
    for name in ("validation", "validation_frames", "min_accuracy", "stall_timeout_s"):
        if out.get(name) == type(spec).model_fields[name].default:
            out.pop(name, None)
    return out


@dataclass
class Position:
    """Where the participant is in the plan."""

    stage: str
    """calibrate | ready | episode | calibrating | survey | done"""
    block: Block | None
    progress: BlockProgress | None
    blocked: str | None = None
    """Why the next episode cannot start now although the participant is ready (no ORBIT
    policy yet): said to the experimenter (Live sessions); the participant page only says
    "please wait for the experimenter" and asks again until it clears."""

    def describe(self, protocol: Protocol, plan: list[Block]) -> dict[str, Any]:
        out: dict[str, Any] = {"stage": self.stage, "blocks": len(plan)}
        if self.block is not None:
            ph = self.block.phase
            out.update(
                block=self.block.index,
                phase=ph.id,
                phase_title=ph.title or ph.id,
                interface=ph.interface,
                session_index=self.block.session_index,
                sessions=ph.sessions,
                episodes=ph.episodes,
                instructions=ph.instructions,
                finetune=ph.finetune,
            )
        if self.progress is not None:
            out.update(episodes_done=self.progress.complete, successes=self.progress.successes)
        if self.blocked is not None:  # only then: recordings of older servers replay exactly
            out["blocked"] = True
        if self.stage == "survey":
            out["survey"] = {
                "phase": self.block.phase.id,
                "likert": list(protocol.survey.likert),
                "scale": protocol.survey.scale,
                "text": list(protocol.survey.free_text),
            }
        out["reward_mode"] = protocol.rewards.mode
        out["reward_key"] = protocol.rewards.key
        return out


class LiveSession:
    """The live state of one participant (survives reconnects while the server runs)."""

    def __init__(self, ctx: LiveContext, ref: ParticipantRef, protocol: Protocol) -> None:
        self.ctx = ctx
        self.ref = ref
        self.protocol = protocol
        self.plan = protocol.plan(ref.order)
        self.position = Position("calibrate", None, None)
        self.intake = FrameIntake(
            ctx.pipelines.new(), ctx.frames_pool, ctx.settings.max_frame_bytes
        )
        self.calibration: CalibrationRun | None = None
        self.episode: EpisodeRun | None = None
        self.policy: ParticipantPolicy | None = None
        self.policies = PolicyLoader(ctx, ref, protocol, self.plan)
        self.writer = EpisodeWriter(ctx.store, ctx.db_pool, ctx.instance_id, ref.code)
        self._directional: tuple[int, DirectionalInterface] | None = None
        self._centering: tuple[int, np.ndarray] | None = None
        """(calibration id, centre) that a centred ORBIT policy's commands are taken relative to."""
        self._ws: WebSocket | None = None
        self._outbox: asyncio.Queue | None = None
        self._conn_done: asyncio.Event | None = None
        self._lock = asyncio.Lock()
        """Serialises stage transitions (episode end, calibration end, survey, start)."""
        self.connected_since: float | None = None
        self._starting = False
        """An episode start (possibly a 5-7 s policy load) is under way: a second start is
        answered "busy" instead of queueing behind it."""
        self.last_calibration: dict[str, Any] | None = None
        self._disconnect_code: int | None = None
        self._cleanup: asyncio.Future | None = None
        self.errors_sent = 0
        self._last_hello_refresh = -float("inf")
        self.messages_dropped = 0
        """Droppable messages (state, frame_ack, pong) not sent because the queue was full."""
        self._overflowed = False
        self.finetune_failures = 0
        self._tasks: set[asyncio.Future] = set()
        """Background store writes (kept referenced until done; asyncio holds tasks weakly)."""
        self.tick_ms: list[float] = []
        self.action_ms: list[float] = []
        """Per action: receive -> features of the frame used, plus the tick's act + step."""
        # Deterministic replay (server/recording): the clock is the wall's, or the client's in
        # control_clock = "client" mode; the recorder (opt-in raw frames) is None by default.
        self.clock = make_clock(getattr(ctx.settings, "control_clock", "wall"))
        self.recorder = open_recorder(ctx, ref, protocol)

    # ---- connection lifecycle --------------------------------------------------------------
    async def run(self, ws: WebSocket) -> None:
        """Serve one WebSocket connection until it closes. A newer connection replaces this one."""
        if self._cleanup is not None and not self._cleanup.done():
            await asyncio.shield(
                self._cleanup
            )  # the previous connection is still writing its abort
        if self._ws is not None:
            if self.recorder is not None:
                self.recorder.disconnected(self.clock())
            await self._replace_connection()
        done = asyncio.Event()
        self._overflowed = False
        # Bounded: a client that never reads must not grow the server's memory (send()).
        self._ws, self._outbox, self._conn_done = ws, asyncio.Queue(self._outbox_size()), done
        self.connected_since = time.time()
        if self.recorder is not None:
            self.recorder.connected(self.clock())
        sender = asyncio.create_task(self._sender(ws, self._outbox))
        ticker = asyncio.create_task(self._control_loop())
        try:
            await self.refresh()
            self.send(
                "welcome",
                participant=self.ref.code,
                study_id=self.ref.study_id,
                protocol={
                    "name": self.protocol.name,
                    "title": self.protocol.title,
                    "total_episodes": self.protocol.total_episodes,
                },
                order=list(self.ref.order),
                control_hz=self.ctx.settings.control_hz,
                inter_episode_s=self.ctx.settings.inter_episode_s,
                calibration=welcome_calibration(self.protocol.calibration),
            )
            self.send_progress()
            await self._receive_loop(ws)
        finally:
            if self.recorder is not None:  # what follows (the abort) reaches no one
                self.recorder.disconnected(self.clock())
            # Shielded: even when this handler is cancelled (server shutdown, a test client
            # tearing down), the interrupted episode is still written as aborted.
            cleanup = asyncio.ensure_future(self._close_connection(ws, ticker, sender, done))
            self._cleanup = cleanup
            await asyncio.shield(cleanup)

    async def _close_connection(
        self, ws: WebSocket, ticker: asyncio.Task, sender: asyncio.Task, done: asyncio.Event
    ) -> None:
        try:
            ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await ticker
            # 1012 (service restart) is what uvicorn gives its handlers when the server stops.
            stopped = self._disconnect_code == 1012
            code = self._disconnect_code
            # A normal close (page closed, reload, server stop) is routine; others (1006: the
            # network or the browser dropped it, 1011: keepalive timeout) are worth a look.
            (log.info if code in (None, 1000, 1001, 1005, 1012) else log.warning)(
                "participant %s: connection closed (code %s)", self.ref.code, code
            )
            await self._abort_running("server stopped" if stopped else "participant disconnected")
            self._disconnect_code = None
            self.calibration = None
            try:
                if self._outbox is not None:
                    self._outbox.put_nowait(None)
            except asyncio.QueueFull:  # a client that stopped reading: nothing to flush
                sender.cancel()
                await asyncio.gather(sender, return_exceptions=True)
            else:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(sender, 2.0)
        finally:
            if self._ws is ws:
                self._ws, self._outbox, self.connected_since = None, None, None
            done.set()

    async def _replace_connection(self) -> None:
        old, done = self._ws, self._conn_done
        self.send("error", code="replaced", message="this session was opened elsewhere")
        with contextlib.suppress(Exception):
            await old.close(code=4000, reason="replaced by a newer connection")
        if done is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(done.wait(), 5.0)

    async def _receive_loop(self, ws: WebSocket) -> None:
        # A token bucket paces how fast one connection's messages are handled (a page sends
        # ~15 frames and a few texts a second): a flood waits here, in TCP backpressure, and
        # cannot take the event loop's time from the other participants.
        rate = float(getattr(self.ctx.settings, "max_messages_per_s", 200.0))
        if self.clock.client:  # deterministic replay (a local tool) runs as fast as it can
            rate = float("inf")
        burst, tokens, last = 2.0 * rate, 2.0 * rate, time.monotonic()
        while True:
            now = time.monotonic()
            tokens = min(burst, tokens + (now - last) * rate)
            last = now
            if tokens < 1.0 and rate != float("inf"):
                await asyncio.sleep((1.0 - tokens) / rate)
                continue
            tokens -= 1.0
            try:
                msg = await ws.receive()
            except WebSocketDisconnect as e:
                self._disconnect_code = e.code
                return
            except RuntimeError:
                return
            if msg["type"] == "websocket.disconnect":
                self._disconnect_code = msg.get("code")
                return
            data, text = msg.get("bytes"), msg.get("text")
            if self._overflowed:
                return  # the outgoing queue overflowed: the connection is being closed
            if data is not None:
                task = self._on_frame(data)
                if task is not None and self.clock.client:
                    await task  # client clock: one frame at a time, in order (replay)
            elif text is not None:
                await self._on_text(text)
            # Let the sender run: a burst of buffered messages would otherwise be handled
            # without a yield and fill the bounded outgoing queue even for a reading client.
            await asyncio.sleep(0)

    async def _sender(self, ws: WebSocket, box: asyncio.Queue) -> None:
        while True:
            item = await box.get()
            if item is None:
                return
            try:
                await ws.send_json(item)
            except Exception:  # the socket is gone; the receive loop will notice
                return

    def _outbox_size(self) -> int:
        return int(getattr(self.ctx.settings, "max_outbox", 256))

    def send(self, kind: str, **fields: Any) -> None:
        box = self._outbox
        if box is None or self._overflowed:
            return
        msg = server_message(kind, **fields)
        if box.full():
            if kind in DROPPABLE:
                self.messages_dropped += 1
                return
            # The browser is not reading: close it (1008) rather than queue without bound.
            self._overflowed = True
            log.warning("participant %s: outgoing queue full; closing (1008)", self.ref.code)
            ws = self._ws
            if ws is not None:
                asyncio.ensure_future(self._close_overflowed(ws))
            return
        if self.recorder is not None:
            self.recorder.sent(self.clock(), msg)
        box.put_nowait(msg)

    async def disconnect(self, code: int, reason: str) -> None:
        """Close the current connection, if any (a revoked link)."""
        ws = self._ws
        if ws is not None:
            with contextlib.suppress(Exception):
                await ws.close(code=code, reason=reason)

    async def _close_overflowed(self, ws: WebSocket) -> None:
        with contextlib.suppress(Exception):
            await ws.close(code=1008, reason="outgoing queue full (client not reading)")

    def send_error(self, code: str, message: str) -> None:
        self.errors_sent += 1
        self.send("error", code=code, message=message)

    def send_progress(self) -> None:
        self.send("progress", **self.position.describe(self.protocol, self.plan))

    # ---- where are we? ---------------------------------------------------------------------
    async def refresh(self) -> Position:
        """Recompute the position from the store (resumable by construction)."""
        progress = await self.ctx.db(self.ctx.records.progress, self.ref, self.plan)
        latest_cal = await self.ctx.db(
            self.ctx.records.latest_calibration_id, self.ref.participant_id
        )
        pos = Position("done", None, None)
        for block, prog in zip(self.plan, progress, strict=True):
            if prog.complete < block.phase.episodes:
                has_cal = (
                    prog.has_calibration if block.fresh_calibration else latest_cal is not None
                )
                needs_cal = block.needs_calibration or (
                    # a policy on centred gaze needs a calibration to centre on
                    block.phase.interface == "orbit"
                    and self.policy is not None
                    and self.policy.centered
                )
                stage = "calibrate" if needs_cal and not has_cal else "ready"
                pos = Position(stage, block, prog)
                break
            if block.survey_after and not prog.has_survey:
                pos = Position("survey", block, prog)
                break
        if self.episode is not None:
            pos.stage = "episode"
        elif self.calibration is not None:
            pos.stage = "calibrating"
        elif pos.stage == "ready" and pos.block.phase.interface == "orbit" and self.policy is None:
            pos.blocked = await self.ctx.db(self.policies.blocker)
        if self.last_calibration is None and latest_cal is not None:
            self.last_calibration = await self.ctx.db(
                self.ctx.records.latest_calibration_summary, self.ref.participant_id
            )
        self.position = pos
        return pos

    # ---- incoming messages -------------------------------------------------------------------
    async def _on_text(self, text: str) -> None:
        t_received = self.clock()
        limit = int(getattr(self.ctx.settings, "max_text_chars", 64 * 1024))
        if len(text) > limit:  # before any parsing (json.loads runs on the event loop)
            self.send_error("too_large", f"text message of {len(text)} characters exceeds {limit}")
            return
        try:
            msg = parse_client_message(text)
        except BadMessage as e:
            self.send_error(e.code, str(e))
            return
        if isinstance(msg, Clock | Tick):
            await self._client_clock_message(msg)
            return
        try:
            if isinstance(msg, Hello):
                # From the store, not the cached position: a page that waits for the
                # experimenter (no policy yet) asks again with hello. At most one store
                # read per HELLO_REFRESH_S: a flood of hellos (two selects each) held the
                # database thread and the GIL and slowed every other request
                # (benchmarks/attack.py, ws_client_not_reading). A hello that comes sooner
                # waits (this connection's receive loop, nobody else's), then reads.
                wait = self._last_hello_refresh + HELLO_REFRESH_S - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                self._last_hello_refresh = time.monotonic()
                async with self._lock:
                    await self.refresh()
                self.send_progress()
            elif isinstance(msg, Ping):
                self.send("pong", t=msg.t, server_time=time.time())
            elif isinstance(msg, Calibrate):
                await self._start_calibration(t_received)
            elif isinstance(msg, Cancel):
                await self._cancel_calibration()
            elif isinstance(msg, Start):
                await self._start_episode()
            elif isinstance(msg, Reward):
                await self._user_reward()
            elif isinstance(msg, Survey):
                await self._survey(msg)
        except BadMessage as e:
            self.send_error(e.code, str(e))
        except Exception as e:  # never let one message kill the session; say what happened
            log.exception("participant %s: %s failed", self.ref.code, type(msg).__name__)
            # The page shows participants a plain text for server errors; the detail is for
            # the experimenter's console and the log (which has the traceback), and names no
            # Python exception class. Cut short: no long copies of bad input in replies.
            self.send_error("server_error", str(e)[:200] or "the server could not do that")
        finally:
            if self.recorder is not None:  # written when its effect is done (replay order)
                self.recorder.text(t_received, text)

    async def _client_clock_message(self, msg: Clock | Tick) -> None:
        """control_clock = "client" (replay): the client sets the time and asks for ticks."""
        if not self.clock.client:
            self.send_error(
                "wrong_mode",
                f"{msg.type!r} messages need a server started with "
                "control_clock = 'client' (deterministic replay)",
            )
            return
        self.clock.set(msg.t, getattr(msg, "done", None))
        if isinstance(msg, Tick) and self.episode is not None:
            await self._guarded_tick(self.episode)

    def _on_frame(self, data: bytes) -> asyncio.Future | None:
        received_at = self.clock()
        seq, fut, outcome = self.intake.try_start(data)
        if outcome is not None:
            if self.recorder is not None:
                self.recorder.frame_skipped(seq, received_at, outcome.status, len(data))
            self._ack(outcome)
            return None
        return asyncio.ensure_future(self._finish_frame(seq, fut, received_at, data))

    async def _finish_frame(
        self, seq: int, fut: asyncio.Future, received_at: float, data: bytes
    ) -> None:
        out = await self.intake.finish(seq, fut, received_at)
        done_at = self.clock.frame_done()
        if self.recorder is not None:
            self.recorder.frame(seq, received_at, done_at, data, out.status, out.features)
        # Calibration messages (next target) go out before the ack, so a page that sends its
        # next frame on the ack already shows the new target.
        if out.status == "ok" and self.calibration is not None:
            await self._calibration_frame(out.features, received_at, done_at)
        self._ack(out)

    def _ack(self, out: FrameOutcome) -> None:
        self.send(
            "frame_ack", seq=out.seq, status=out.status, reason=out.reason, ms=round(out.ms, 2)
        )

    # ---- calibration ---------------------------------------------------------------------------
    async def _start_calibration(self, requested_at: float | None = None) -> None:
        async with self._lock:
            await self.refresh()
            if self.position.stage in ("episode", "calibrating"):
                raise BadMessage(
                    "wrong_stage", f"cannot calibrate during stage {self.position.stage!r}"
                )
            if self.position.block is None:
                raise BadMessage("wrong_stage", "the protocol is finished; nothing to calibrate")
            spec = self.protocol.calibration
            # Settle time counts from the request's arrival (the target shows a DB round trip,
            # ~ms, later): the recorded arrival time then makes a replay exact (server/recording).
            self.calibration = CalibrationRun(
                spec.directions,
                spec.frames_per_target,
                spec.settle_s,
                shown_at=self.clock() if requested_at is None else requested_at,
                validation=tuple(spec.validation),
                validation_frames=spec.validation_frames or 0,
            )
            self.position.stage = "calibrating"
            self.send_progress()
            self.send("calibration_target", **self.calibration.target_message())

    async def _calibration_frame(
        self, features: np.ndarray, received_at: float, done_at: float
    ) -> None:
        run = self.calibration
        if run is None or not run.offer(features, received_at):
            return
        extra = {"validation": True} if run.in_validation else {}
        self.send(
            "calibration_progress",
            direction=run.direction,
            collected=run.collected_for_target,
            needed=run.needed,
            **extra,
        )
        if not run.target_complete():
            return
        run.advance(done_at)
        if not run.finished:
            self.send("calibration_target", **run.target_message())
            return
        async with self._lock:
            if self.calibration is not run:
                return
            self.calibration = None
            await self._finish_calibration(run)

    async def _cancel_calibration(self) -> None:
        """The page gave up on a calibration (the participant pressed Cancel, or no frame
        counted for calibration.stall_timeout_s): nothing is stored."""
        async with self._lock:
            if self.calibration is None:
                raise BadMessage("wrong_stage", "no calibration is running")
            self.calibration = None
            await self.refresh()
            self.send("calibration_cancelled")
            self.send_progress()

    async def _finish_calibration(self, run: CalibrationRun) -> None:
        feats, positions, labels = run.arrays()
        estimator = GazeEstimator().fit(feats, positions)
        iface = DirectionalInterface(self.protocol.domain, estimator)
        from interface.directional import direction_of

        train_acc = float(np.mean(direction_of(estimator.predict(feats)) == labels))
        params = iface.to_dict()
        spec = self.protocol.calibration
        accepted, validation = True, None
        vfeats, vlabels = run.validation_arrays()
        if len(vlabels):
            # Decoded with the estimator fitted above on the calibration targets only.
            hits = direction_of(estimator.predict(vfeats)) == vlabels
            acc = float(np.mean(hits))
            accepted = spec.min_accuracy is None or acc >= spec.min_accuracy
            validation = {
                "accuracy": round(acc, 4),
                "n_samples": int(len(vlabels)),
                "targets": list(spec.validation),
                "per_target": {
                    d: round(float(np.mean(hits[vlabels == lab])), 4)
                    for d in spec.validation
                    for lab in [TARGET_LABELS[d]]
                    if np.any(vlabels == lab)
                },
                "min_accuracy": spec.min_accuracy,
                "accepted": accepted,
            }
            params["validation"] = validation
        block = self.position.block
        sid = await self.ctx.db(self.ctx.records.ensure_block_session, self.ref, block)
        cal_id = await self.ctx.db(
            self.ctx.store.add_calibration,
            sid,
            "directional" if accepted else REJECTED_CALIBRATION,
            params,
            feats,
            positions,
            labels,
        )
        if accepted:
            self._directional = (cal_id, iface)
        self.last_calibration = {
            "calibration_id": cal_id,
            "accepted": accepted,
            "n_samples": int(len(feats)),
            "validation": validation,
        }
        done: dict[str, Any] = {
            "calibration_id": cal_id,
            "n_samples": len(feats),
            "train_accuracy": round(train_acc, 4),
        }
        if validation is not None:
            done.update(
                validation_accuracy=validation["accuracy"],
                min_accuracy=spec.min_accuracy,
                accepted=accepted,
            )
        self.send("calibration_done", **done)
        await self.refresh()
        self.send_progress()

    # ---- episodes ------------------------------------------------------------------------------
    async def _interface_for(self, block: Block) -> Any:
        ph = block.phase
        if ph.interface == "directional":
            cal_id = await self.ctx.db(
                self.ctx.records.latest_calibration_id, self.ref.participant_id
            )
            if cal_id is None:
                raise BadMessage("needs_calibration", "calibrate first")
            if self._directional is None or self._directional[0] != cal_id:
                rec = await self.ctx.db(self.ctx.store.get_calibration, cal_id)
                self._directional = (cal_id, DirectionalInterface.from_dict(rec.params))
            return self._directional[1]
        if self.policy is None:
            blocker = await self.ctx.db(self.policies.blocker)
            if blocker is not None:
                raise BadMessage("policy_unavailable", blocker)
            self.send("loading", what="ORBIT policy")
            try:
                self.policy = await asyncio.get_running_loop().run_in_executor(
                    self.ctx.finetune_pool, self.policies.load, block
                )
            except Exception as e:  # unreadable checkpoint, missing offline data, ...
                log.exception("participant %s: the ORBIT policy could not be loaded", self.ref.code)
                self.policies.failed(str(e), await self.ctx.db(self.policies.checkpoint_stamp))
                raise BadMessage("policy_unavailable", str(e)) from None
        iface = self.policy.interface_for_next_episode()
        if not self.policy.centered:
            return iface
        # Pretrained on gaze centred on each episode's calibration (interface/centering.py):
        # the commands are taken relative to this participant's newest accepted calibration.
        cal_id = await self.ctx.db(self.ctx.records.latest_calibration_id, self.ref.participant_id)
        if cal_id is None:
            raise BadMessage(
                "needs_calibration",
                "calibrate first: this study's ORBIT policy reads gaze relative to the "
                "participant's calibration",
            )
        if self._centering is None or self._centering[0] != cal_id:
            center = await self.ctx.db(self.ctx.records.calibration_center, cal_id)
            self._centering = (cal_id, center)
        return CenteredInterface(iface, self._centering[1])

    def _calibration_of(self, iface: Any) -> int | None:
        """The calibration an episode driven by `iface` depends on (stored in its meta)."""
        if isinstance(iface, CenteredInterface) and self._centering is not None:
            return self._centering[0]
        return self._directional[0] if self._directional else None

    @staticmethod
    def _for_learning(run: EpisodeRun, episode: Episode) -> Episode:
        """The episode as the fine-tuner must see it: the commands its interface acted on
        (centred when the policy is; the store keeps them raw)."""
        if isinstance(run.interface, CenteredInterface):
            return centered_episode(episode, run.interface.center)
        return episode

    async def _start_episode(self) -> None:
        if self._starting:
            raise BadMessage("busy", "the episode is already starting")
        self._starting = True
        try:
            await self._start_episode_locked()
        finally:
            self._starting = False

    async def _start_episode_locked(self) -> None:
        async with self._lock:
            await self.refresh()
            pos = self.position
            if pos.stage != "ready":
                hint = {
                    "calibrate": "calibrate first",
                    "survey": "answer the survey first",
                    "done": "the protocol is finished",
                }.get(pos.stage, "")
                raise BadMessage(
                    "wrong_stage",
                    f"cannot start an episode during stage {pos.stage!r}"
                    + (f": {hint}" if hint else ""),
                )
            block = pos.block
            iface = await self._interface_for(block)
            sid = await self.ctx.db(self.ctx.records.ensure_block_session, self.ref, block)
            # Attempts = complete + aborted + open rows of the block, counted before this
            # episode's own row is opened: the same number (and so the same seed) as when
            # episodes were written only at their end. An episode a crash left open is kept
            # (aborted) and counts as an attempt, so the retry gets a fresh seed.
            attempt = pos.progress.attempts
            seed = int(
                np.random.SeedSequence(
                    [self.protocol.seed, zlib.crc32(self.ref.code.encode()), block.index, attempt]
                ).generate_state(1)[0]
            )
            run = EpisodeRun(
                domain_name=self.protocol.domain,
                interface=iface,
                seed=seed,
                block_index=block.index,
                episode_index=pos.progress.complete,
                max_steps=self.protocol.max_steps,
                meta={
                    "participant": self.ref.code,
                    "phase": block.phase.id,
                    "attempt": attempt,
                    "control_hz": self.ctx.settings.control_hz,
                    "reward_mode": self.protocol.rewards.mode,
                    "calibration_id": self._calibration_of(iface),
                },
            )
            latest = self.intake.latest
            cd = latest.shape[-1] if latest is not None else FEATURE_DIM
            run.episode_id = await self.ctx.db(self.writer.open, run, sid, cd)
            self.episode = run
            self.position.stage = "episode"
            self.send(
                "episode_start",
                episode=run.episode_index,
                of=block.phase.episodes,
                phase=block.phase.id,
                interface=getattr(iface, "kind", block.phase.interface),
                policy_version=str(getattr(iface, "version", "")),
                scene=run.scene(),
            )

    async def _user_reward(self) -> None:
        if self.protocol.rewards.mode != "key":
            raise BadMessage("wrong_stage", "this protocol uses automatic rewards (goal reached)")
        run = self.episode
        if run is None:
            raise BadMessage("wrong_stage", "no episode is running")
        if run.length == 0:
            raise BadMessage("wrong_stage", "the episode has no steps yet")
        await self._end_episode(run, "complete", success=True)

    async def _abort_running(self, reason: str) -> None:
        run = self.episode
        if run is not None:
            await self._end_episode(run, "aborted", success=False, reason=reason)

    async def _end_episode(
        self, run: EpisodeRun, status: str, success: bool, reason: str = ""
    ) -> None:
        async with self._lock:
            if self.episode is not run:
                return  # already ended (e.g. reward key and goal in the same tick)
            self.episode = None
            dropped = self.intake.stats.dropped
            extra = {"frames_dropped_total": dropped}
            if reason:
                extra["abort_reason"] = reason
            episode = run.to_episode(success, extra)
            block = self.plan[run.block_index]
            sid = await self.ctx.db(self.ctx.records.ensure_block_session, self.ref, block)
            try:
                episode_id = await self.ctx.db(self.writer.end, run, episode, sid, status)
            except Exception as e:
                log.exception("could not store episode of %s", self.ref.code)
                self.send_error("store_error", f"the episode could not be saved: {e}")
                episode_id = None
            await self.refresh()
            prog = self.position.progress
            self.send(
                "episode_end",
                episode=run.episode_index,
                status=status,
                success=bool(success),
                steps=run.length,
                episode_id=episode_id,
                successes=prog.successes if prog and self.position.block is block else None,
            )
            if (
                status == "complete"
                and block.phase.finetune
                and self.policy is not None
                and run.length
            ):
                fut = self.policy.submit(self._for_learning(run, episode))
                if fut is not None:
                    fut.add_done_callback(lambda f, sid=sid: self._update_done(f, sid))
            self.send_progress()

    def _update_done(self, fut: asyncio.Future, session_id: int | None = None) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        rec: UpdateRecord | None = None if exc else fut.result()
        if rec is not None and rec.guard_event is not None:
            self._log_guard_event(rec.guard_event, session_id)
        if rec is None or not rec.ok:
            self.finetune_failures += 1
            self.send(
                "policy",
                ok=False,
                error=str(exc) if exc else rec.error,
                updates=self.policy.updates_done if self.policy else 0,
            )
            return
        self.send(
            "policy",
            ok=True,
            updates=rec.index,
            seconds=round(rec.seconds, 3),
            losses={k: round(v, 5) for k, v in rec.losses.items()},
        )

    def _log_guard_event(self, event: dict, session_id: int | None) -> None:
        """The fine-tuning guard swapped back (or froze): a `policy_events` row in the store
        (the experimenter page lists them), and a line in the server log."""
        log.warning(
            "participant %s: fine-tuning guard %s at online episode %s (window %s/%s vs %s/%s)",
            self.ref.code,
            event["kind"],
            event["episode"],
            event["window_successes"],
            event["window_episodes"],
            event["champion_successes"],
            event["champion_episodes"],
        )

        async def write() -> None:
            try:
                await self.ctx.db(
                    self.ctx.records.log_guard_event, self.ref.participant_id, event, session_id
                )
            except Exception:
                log.exception("could not store the guard event of %s", self.ref.code)

        task = asyncio.ensure_future(write())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ---- control loop ---------------------------------------------------------------------------
    async def _control_loop(self) -> None:
        if self.clock.client:
            return  # the client sends the ticks (deterministic replay)
        period = 1.0 / self.ctx.settings.control_hz
        loop = asyncio.get_running_loop()
        next_tick = loop.time() + period
        while True:
            await asyncio.sleep(max(0.0, next_tick - loop.time()))
            next_tick += period
            if loop.time() - next_tick > period:  # fell behind (e.g. suspended): skip, do not burst
                next_tick = loop.time() + period
            run = self.episode
            if run is not None:
                await self._guarded_tick(run)

    async def _guarded_tick(self, run: EpisodeRun) -> None:
        """One control tick of either clock; a tick that fails aborts the episode (said to the
        page), never the session."""
        try:
            await self._tick(run)
        except Exception as e:
            log.exception("control tick failed for %s", self.ref.code)
            self.send_error("server_error", f"control step failed: {e}")
            await self._abort_running(f"control step failed: {e}")

    async def _tick(self, run: EpisodeRun) -> None:
        if self.recorder is not None:
            self.recorder.tick(self.clock())
        if run.done:
            return  # its end is being written
        feats, frame_ms = self.intake.latest, self.intake.latest_ms
        stale = feats is None or self.intake.age(self.clock()) > self.ctx.settings.stale_features_s
        if stale:
            run.paused_ticks += 1
            reason = (
                "face not found: centre your face in the camera view"
                if self.intake.latest_status == "no_face"
                else "waiting for camera frames"
            )
            # Sent again when the reason changes: frames that stop arriving pause with
            # "waiting", and the no-face frame processed after that tells the real cause.
            if not run.paused or reason != run.paused_reason:
                run.paused, run.paused_reason = True, reason
                self.send("paused", reason=reason)
            return
        if run.paused:
            run.paused = False
            self.send("resumed")
        t0 = time.perf_counter()
        if self.ctx.settings.inline_ticks:
            # act + step take ~0.1 ms (directional) to ~1 ms (ORBIT, small MLPs): cheaper inline
            # than a thread hop, which under CPU contention waits for a scheduler wake-up.
            action, done = run.step(feats)
        else:
            action, done = await asyncio.get_running_loop().run_in_executor(
                self.ctx.control_pool, run.step, feats
            )
        tick_ms = (time.perf_counter() - t0) * 1000.0
        self.tick_ms.append(tick_ms)
        # Server time from the bytes of the frame behind this action to the action itself
        # (the wait for the fixed-rate tick in between is by design and not counted).
        self.action_ms.append(frame_ms + tick_ms)
        if len(self.tick_ms) > 600:
            del self.tick_ms[:300]
            del self.action_ms[:300]
        if self.episode is not run:
            return
        self.writer.queue_steps(run)
        agent = [float(v) for v in run.state[:2]]
        self.send("state", t=run.length, agent=agent, action=action)
        feed = self.ctx.live_feed
        if feed is not None:  # the experimenter's viser monitor (orbit serve --monitor-port)
            try:  # a lock-guarded deque append: never waits on the monitor's drawing
                # keyed by study and code: codes (P01...) repeat across studies
                feed.push(
                    f"study{self.ref.study_id}-{self.ref.code}",
                    agent,
                    t=run.length - 1,
                    goal=run.goal,
                    action=action,
                    latency_ms=tick_ms,
                    done=bool(done),
                    success=run.env_success if done else None,
                )
            except ValueError:
                log.warning("live feed rejected a state of %s", self.ref.code)
        if done:
            auto = self.protocol.rewards.mode == "auto"
            await self._end_episode(run, "complete", success=run.env_success if auto else False)

    # ---- survey ---------------------------------------------------------------------------------
    async def _survey(self, msg: Survey) -> None:
        async with self._lock:
            await self.refresh()
            pos = self.position
            if pos.stage != "survey":
                raise BadMessage("wrong_stage", f"no survey is due (stage {pos.stage!r})")
            if msg.phase != pos.block.phase.id:
                raise BadMessage(
                    "bad_fields",
                    f"survey is for phase {pos.block.phase.id!r}, got {msg.phase[:MAX_ECHO]!r}",
                )
            try:
                answers = self.protocol.survey.answers(msg.likert, msg.text)
            except ValueError as e:
                raise BadMessage("bad_fields", str(e)) from None
            sid = pos.progress.session_id
            try:  # one transaction: the survey counts as done once one answer exists
                await self.ctx.db(self.ctx.store.add_survey_answers, sid, answers, True)
            except Exception as e:
                log.exception("could not store the survey of %s", self.ref.code)
                raise BadMessage(
                    "store_error", "the survey could not be saved; send it again"
                ) from e
            self.send("survey_saved", phase=msg.phase)
            await self.refresh()
            self.send_progress()

    # ---- experimenter view -----------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        pos = self.position
        ticks = np.asarray(self.tick_ms[-300:], float)
        out: dict[str, Any] = {
            "participant_id": self.ref.participant_id,
            "code": self.ref.code,
            "study_id": self.ref.study_id,
            "connected": self._ws is not None,
            "stage": pos.stage,
            "phase": pos.block.phase.id if pos.block else None,
            "block": pos.block.index if pos.block else None,
            "episodes_done": pos.progress.complete if pos.progress else None,
            "episodes": pos.block.phase.episodes if pos.block else None,
            "successes": pos.progress.successes if pos.progress else None,
            "current_episode_steps": self.episode.length if self.episode else None,
            "frames": self.intake.stats.summary(),
            "tick_p95_ms": round(float(np.percentile(ticks, 95)), 3) if len(ticks) else None,
            "errors_sent": self.errors_sent,
            "messages_dropped": self.messages_dropped,
            "blocked": pos.blocked,
            "starting": self._starting,
            "calibration": self.last_calibration,
        }
        if self.policy is not None:
            out["policy"] = {
                "version": self.policy.version,
                "updates": self.policy.updates_done,
                "busy": self.policy.busy,
                "failures": self.finetune_failures,
                "resumed_from": self.policy.resumed_from,
                "guard": self.policy.guard,
            }
        return out
