"""Server settings: one dataclass, filled by `orbit serve` flags or by tests."""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from pathlib import Path

from studies.protocol import PROTOCOL_DIR

DEFAULT_CONTROL_HZ = 5.5
"""Control-loop rate. The paper's episodes take ~18 s for ~98 steps (Sec. 4, Table II), i.e.
~5.4 steps/s; 5.5 Hz (182 ms per step) reproduces that pace. The frame rate (browser, ~15 fps)
is independent: each tick acts on the newest features."""


@dataclass
class Settings:
    """Everything the live server needs to start. Defaults suit a single lab machine."""

    db_url: str = "sqlite:///orbit.db"
    """SQLAlchemy URL of the episode store (SQLite file by default; PostgreSQL works too)."""
    host: str = "127.0.0.1"
    """Interface to bind (loopback by default: participants use the lab machine's browser)."""
    port: int = 8000
    """TCP port."""
    token: str = field(default_factory=lambda: secrets.token_urlsafe(18))
    """Experimenter token: required as ``Authorization: Bearer`` by every /api/ experimenter
    route, checked before the request body is read (server/security.py)."""
    ckpt: Path | None = None
    """Pretrained ORBIT checkpoint for orbit phases, unless a study has its own (pretrain job)."""
    offline_npz: Path | None = None
    """Offline dataset (TrajectoryDataset.save_npz) for fine-tuning, when the protocol's
    `offline_study` is not in this database."""
    runs_dir: Path = Path("runs/server")
    """Per-participant fine-tuned checkpoints, pretraining jobs and exports go under here."""
    protocol_dir: Path = PROTOCOL_DIR
    """Where protocol files are looked up by name."""
    extra_protocol_dirs: list[Path] = field(default_factory=list)
    """More protocol folders (`orbit serve --protocols DIR`), searched after protocol_dir: a
    lab keeps its own protocols outside the source tree."""
    control_hz: float = DEFAULT_CONTROL_HZ
    """Fixed control-loop rate (steps per second), decoupled from the frame rate."""
    featurizer: str = "appearance"
    """gaze featurizer name (gaze.make_featurizer)."""
    frame_workers: int = 2
    """Threads that decode + featurise frames (OpenCV releases the GIL; 2 = this machine's
    cores). With frame_processes > 0 they only wait on the gaze processes, and the server uses
    at least two per process, so that a worker does not sit idle while every thread waits on
    another (results/server/README.md)."""
    frame_processes: int = 0
    """0: featurise in the frame threads, in the server's process. N > 0: in N spawned gaze
    worker processes (server/live/gaze_processes.py), each participant's pipeline pinned to
    one, so frame work is not bound to one interpreter's GIL (results/server measures both).
    Custom pipeline factories (tests) always run in-process."""
    inline_ticks: bool = True
    """Run each control tick (interface.act + env step, ~0.1-1 ms) on the event loop instead of
    the control thread (measured in benchmarks/bench_server.py)."""
    finetune_workers: int = 1
    """Threads that wait on ORBIT fine-tuning updates and load policies."""
    finetune_process: bool = True
    """Run fine-tuning in a separate low-priority process (no GIL shared with the frame loop);
    False runs it in a thread of this process (simpler to debug, but slows frames; see the
    bench)."""
    finetune_priority: str = "idle"
    """That process's CPU priority: "idle" (Linux SCHED_IDLE: it only gets cores the live loop
    leaves free) or a nice value like "10" (when other CPU jobs share the machine and would
    starve an idle-priority worker)."""
    finetune_guard: bool = True
    """Guard fine-tuning (interface/orbit/guard.py, GuardConfig's rule): keep the last policy
    that did well and swap back to it when online success falls clearly below it; each swap is
    a `policy_events` row and shows on the experimenter page and the monitor. The live server
    takes its record from the first online window (`start_record="online"`), so fine-tuning
    starts at the first episode as in Alg. 1; offline runs (`orbit recorded --guard`) play the
    record with the pretrained weights untuned."""
    stale_features_s: float = 1.0
    """The agent pauses (and the page says "face not found") when the newest usable features are
    older than this. The paper does not say what happens when tracking drops; pausing avoids
    logging steps driven by a frame of the past."""
    max_frame_bytes: int = 2_000_000
    """Larger frames are answered with an in-band `invalid_frame` ack naming the limit, and the
    session goes on (a 640x480 JPEG is ~30-80 KB)."""
    max_frame_pixels: int = 640 * 480
    """Frames with more pixels are refused: the page's canvas is always 640x480, and this
    bounds each decode (a 640x480 JPEG of noise, the worst case, decodes in ~15 ms)."""
    max_message_bytes: int = 2_000_000 + 64 * 1024
    """WebSocket transport limit (uvicorn ws_max_size), just above the frame limit: a message
    is buffered whole before the server sees it, so this bounds what one message costs.
    Frames between max_frame_bytes and this get the in-band error above; larger messages
    close the connection with code 1009."""
    max_text_chars: int = 64 * 1024
    """Text (JSON) messages longer than this are answered with a `too_large` error without
    being parsed (the largest real one, a survey, is a few KB)."""
    max_messages_per_s: float = 200.0
    """Messages one connection may have handled per second (bursts of twice that): more wait,
    unread, so a flood from one link slows only that link."""
    max_outbox: int = 256
    """Messages queued to one browser. When full (a client that does not read), `state`,
    `frame_ack` and `pong` are dropped; anything else closes the connection with 1008."""
    auth_failure_delay_s: float = 0.25
    """Each wrong experimenter token is answered after this delay, at most 4 at a time
    (server/security.py): at most 16 guesses a second, however many connections."""
    max_body_bytes: int = 1_000_000
    """HTTP request bodies over this are refused with 413 before they are read (a posted
    protocol is a few KB)."""
    inter_episode_s: float = 1.5
    """The page shows the episode result this long before asking for the next episode."""
    torch_threads: int = 1
    """torch intra-op threads in the server process (2 shared cores: more only oversubscribes)."""
    control_clock: str = "wall"
    """wall: the control loop ticks at control_hz by itself (live). client: the client sets the
    time and sends the ticks, frames are processed in order (deterministic replay, `orbit
    replay`)."""
    record_frames: bool = False
    """Record every session's raw JPEG frames + timing (server/recording; personal data, opt-in;
    a protocol can also ask for it with record_frames = true)."""
    recordings_dir: Path | None = None
    """Where recordings go (default runs_dir/recordings)."""
    monitor_port: int | None = None
    """Start the viser monitor (server/monitor) on this port in the server process, fed every
    live state by the sessions (None: no monitor; 0: any free port). Binds `monitor_host`."""
    monitor_host: str = "127.0.0.1"
    """Interface the monitor binds. It has no authentication, so loopback by default even
    when `host` is public (reach it through an SSH tunnel, or set it on purpose)."""

    instance_id: str | None = None
    """This server's name as the owner of the episodes it records (default: host name and
    port, so a restarted server finds its own open episodes and aborts them; servers sharing
    one database must differ in it). See `lease_ttl_s`."""
    lease_ttl_s: float = 30.0
    """A server renews the leases of its open episodes every third of this; an open
    episode whose lease is older is a crashed server's, and any server aborts it."""

    @property
    def protocol_dirs(self) -> list[Path]:
        """Every folder protocols are looked up in by name, in order."""
        return [self.protocol_dir, *self.extra_protocol_dirs]

    def __post_init__(self) -> None:
        if self.control_hz <= 0 or self.control_hz > 60:
            raise ValueError(f"control_hz must be in (0, 60], got {self.control_hz}")
        if not self.token or len(self.token) < 16:  # a guessable token guards every study
            raise ValueError("the experimenter token must have at least 16 characters")
        if self.frame_processes < 0 or self.frame_workers < 1:
            raise ValueError(
                f"frame_processes must be >= 0 and frame_workers >= 1, got "
                f"{self.frame_processes} and {self.frame_workers}"
            )
        if self.control_clock not in ("wall", "client"):
            raise ValueError(
                f"control_clock must be 'wall' or 'client', got {self.control_clock!r}"
            )
        if self.monitor_port is not None and not (
            0 <= self.monitor_port <= 65535 and (self.monitor_port != self.port or self.port == 0)
        ):
            raise ValueError(
                f"monitor_port must be a free TCP port other than the server's "
                f"({self.port}), got {self.monitor_port}"
            )
        if self.lease_ttl_s <= 0:
            raise ValueError(f"lease_ttl_s must be positive, got {self.lease_ttl_s}")
        if self.recordings_dir is not None:
            self.recordings_dir = Path(self.recordings_dir)
        self.runs_dir = Path(self.runs_dir)
        self.protocol_dir = Path(self.protocol_dir)
        self.extra_protocol_dirs = [Path(d) for d in self.extra_protocol_dirs]
        for d in self.extra_protocol_dirs:
            if not d.is_dir():
                raise ValueError(f"protocol folder not found: {d}")
        if self.ckpt is not None:
            self.ckpt = Path(self.ckpt)
        if self.offline_npz is not None:
            self.offline_npz = Path(self.offline_npz)
