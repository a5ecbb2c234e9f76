"""The experimenter's viser monitor: the navigation scene in 3-D, latents, commands, plots.

    orbit monitor --db sqlite:///orbit.db --port 8080 [--ckpt pretrained.pt]

or, inside the server process (live states pushed by the control loop):

    from server.monitor import start_monitor, push_live_state
    monitor = start_monitor(settings.db_url, port=8080)        # non-blocking
    push_live_state(session_id, agent_xy, t=t, goal=g, latency_ms=ms)

What it shows (all read through `EpisodeStore`):

- centre: the four-rooms arena (walls, doors, goal corners from
  interface/domains/navigation.py) with the most recent stored trajectories
  (coloured by success, goal or interface; optionally with time as height) and
  the live ones: pushed into `LIVE_FEED` by an in-process server, or read from
  the store's *open* episodes when the monitor runs in its own process;
- right: the trajectory-encoder latents e_phi(tau) of stored episodes, coloured
  by goal or by success (the paper's diagnostic for the pushing-task
  discriminator: with a good encoder, latents cluster by goal, not by success);
  needs `--ckpt` (an ORBIT checkpoint);
- left: the 128-D commands projected by PCA to 3-D, coloured by intended goal;
- side panel: counts, per-interface rolling success and step latency (live
  latencies from the feed; otherwise each stored episode's wall time per step), and the
  fine-tuning guard's swaps back (the store's `policy_events`, newest first).

The monitor only reads; it never writes to the store.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from interface.dataset import Episode
from interface.domains import navigation as nav
from server.monitor import scene
from server.monitor.feed import LIVE_FEED, FeedSnapshot, LiveFeed

log = logging.getLogger(__name__)

LATENT_OFFSET = np.array([1.45, 0.0, 0.0], np.float32)
"""Centre of the latent panel (right of the arena)."""
COMMAND_OFFSET = np.array([-1.45, 0.0, 0.0], np.float32)
"""Centre of the command-projection panel (left of the arena)."""
PANEL_HALF = 0.55
"""Half-size of each side panel's cube."""


@dataclass
class MonitorConfig:
    """How the monitor connects and how much it draws."""

    db_url: str
    """SQLAlchemy URL (or SQLite path) of the episode store."""
    host: str = "127.0.0.1"
    """Interface to bind (loopback by default; it shows study data)."""
    port: int = 8080
    """The monitor's own port (the FastAPI server has another)."""
    ckpt: Path | None = None
    """ORBIT checkpoint whose trajectory encoder embeds the episodes (latent panel)."""
    domain: str = "nav"
    """Which domain's episodes to show (the arena drawing is navigation's)."""
    max_episodes: int = 400
    """Most recent complete episodes kept in memory (latents, commands, plots)."""
    draw_episodes: int = 60
    """Of those, how many trajectories to draw in the arena initially (a GUI slider changes it)."""
    poll_s: float = 2.0
    """Seconds between store polls for new and open episodes."""
    live_poll_s: float = 0.2
    """Seconds between redraws of the live feed."""
    max_command_points: int = 3000
    """Commands subsampled for the PCA panel."""


class Monitor:
    """A viser server that draws the episode store and the live feed."""

    def __init__(self, cfg: MonitorConfig, feed: LiveFeed | None = None) -> None:
        from studies.store import EpisodeStore

        self.cfg = cfg
        self.feed = feed if feed is not None else LIVE_FEED
        self.agent = None
        if cfg.ckpt is not None:  # checked before the store is opened: a bad one leaks nothing
            from interface.orbit.agent import OrbitAgent

            self.agent = OrbitAgent.load(cfg.ckpt)
            if self.agent.cfg.domain != cfg.domain:
                raise ValueError(
                    f"checkpoint {cfg.ckpt} is for domain {self.agent.cfg.domain!r}, "
                    f"the monitor shows {cfg.domain!r}"
                )
        self.store = EpisodeStore(cfg.db_url)
        self.episodes: list[Episode] = []
        self._last_id = 0
        self._latents: np.ndarray | None = None
        self._open_tracks: dict[str, tuple[int, np.ndarray]] = {}
        self._feed_version = -1
        self._live_names: set[str] = set()
        self._n_live = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.server = None

    # ---- lifecycle
    def start(self) -> Monitor:
        import viser

        self.server = viser.ViserServer(host=self.cfg.host, port=self.cfg.port, verbose=False)
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        # Aimed right of the arena's centre: the GUI panel covers the right of the canvas.
        cam.position = (0.5, -2.45, 2.45)
        cam.look_at = (0.5, 0.1, 0.0)
        self._build_gui()
        self._draw_static()
        self.refresh()
        self._thread = threading.Thread(target=self._loop, name="orbit-monitor", daemon=True)
        self._thread.start()
        return self

    @property
    def port(self) -> int:
        return int(self.server.get_port()) if self.server is not None else self.cfg.port

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.server is not None:
            self.server.stop()
        self.store.close()

    def _loop(self) -> None:
        next_poll = time.monotonic() + self.cfg.poll_s
        while not self._stop.wait(self.cfg.live_poll_s):
            try:
                if time.monotonic() >= next_poll:
                    self.refresh()
                    next_poll = time.monotonic() + self.cfg.poll_s
                else:
                    self._draw_live()
            except Exception:  # keep the monitor alive; the next poll retries
                log.exception("monitor refresh failed")

    # ---- data
    def _poll_store(self) -> bool:
        """Load complete episodes newer than the last seen one; True if any arrived."""
        ids = [
            i
            for i in self.store.episode_ids(domain=self.cfg.domain, status="complete")
            if i > self._last_id
        ]
        if not ids:
            return False
        ids = ids[-self.cfg.max_episodes :]
        new = [self.store.get_episode(i) for i in ids]
        self.episodes = (self.episodes + new)[-self.cfg.max_episodes :]
        self._last_id = ids[-1]
        if self.agent is not None:
            self._latents = scene.episode_latents(self.agent, self.episodes)
        return True

    def _poll_open(self) -> None:
        """Episodes the live server is recording right now (status "open"), as live tracks."""
        tracks = {}
        for i in self.store.episode_ids(domain=self.cfg.domain, status="open")[-16:]:
            e = self.store.get_episode(i)
            if e.length:
                tracks[f"store-{i}"] = (e.goal, scene.episode_path(e))
        self._open_tracks = tracks

    def refresh(self) -> None:
        """Poll the store and redraw everything that depends on it."""
        with self._lock:
            changed = self._poll_store()
            self._poll_open()
            if changed:
                self._draw_history()
                self._draw_latents()
                self._draw_commands()
                self._draw_plots()
            self._draw_live(force=True)
            self._draw_summary()
            self._draw_guard()

    # ---- GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_share_button=False)
        self._summary = gui.add_markdown("**ORBIT monitor**: loading ...")
        with gui.add_folder("Trajectories"):
            self._colour_by = gui.add_dropdown(
                "colour by", ("success", "goal", "interface"), initial_value="success"
            )
            self._n_draw = gui.add_slider(
                "recent episodes",
                min=0,
                max=self.cfg.max_episodes,
                step=1,
                initial_value=min(self.cfg.draw_episodes, self.cfg.max_episodes),
            )
            self._time_height = gui.add_checkbox("time as height", initial_value=False)
        with gui.add_folder("Latents & commands"):
            self._latent_colour = gui.add_dropdown(
                "latents coloured by", ("goal", "success"), initial_value="goal"
            )
            self._pca_dims = gui.add_dropdown("command PCA", ("3-D", "2-D"), initial_value="3-D")
            self._latent_note = gui.add_markdown("")
            self._command_note = gui.add_markdown("")
        with gui.add_folder("Fine-tuning guard"):
            self._guard_note = gui.add_markdown("no swap back yet")
        self._refresh_button = gui.add_button("Refresh now")
        self._success_plot = None
        self._latency_plot = None
        self._plot_folder = gui.add_folder("Plots")

        for handle in (self._colour_by, self._n_draw, self._time_height):
            handle.on_update(lambda _e: self._with_lock(self._draw_history))
        self._latent_colour.on_update(lambda _e: self._with_lock(self._draw_latents))
        self._pca_dims.on_update(lambda _e: self._with_lock(self._draw_commands))
        self._refresh_button.on_click(lambda _e: self.refresh())

    def _with_lock(self, fn) -> None:
        with self._lock:
            fn()

    # ---- drawing
    def _draw_static(self) -> None:
        sc = self.server.scene
        if self.cfg.domain != "nav":
            # Other domains (e.g. pushing, for the discriminator diagnostic): latents,
            # commands and plots only.
            sc.add_label(
                "/arena/title",
                f"domain {self.cfg.domain!r}: no arena view",
                position=(0.0, 0.0, 0.0),
                anchor="center-center",
            )
            self._draw_panels()
            return
        h = nav.ARENA_HALF
        sc.add_box(
            "/arena/floor",
            color=(245, 245, 240),
            dimensions=(2 * h, 2 * h, 0.004),
            position=(0.0, 0.0, -0.003),
            cast_shadow=False,
        )
        for i, b in enumerate(scene.wall_boxes()):
            sc.add_box(
                f"/arena/walls/{i}", color=(70, 70, 80), dimensions=b.dimensions, position=b.centre
            )
        for i, g in enumerate(scene.goal_positions()):
            colour = tuple(int(c) for c in scene.GOAL_COLOURS[i % len(scene.GOAL_COLOURS)])
            sc.add_cylinder(
                f"/arena/goals/{i}",
                radius=float(nav.SUCCESS_RADIUS),
                height=0.006,
                color=colour,
                opacity=0.45,
                position=(float(g[0]), float(g[1]), 0.003),
            )
            sc.add_label(
                f"/arena/goals/{i}/label",
                f"goal {i}",
                position=(0.0, 0.0, 0.06),
                anchor="bottom-center",
            )
        for i, (dx, dy) in enumerate(nav.DOOR_CENTRES):
            sc.add_box(
                f"/arena/doors/{i}",
                color=(31, 119, 180),
                dimensions=(0.04, 0.04, 0.004),
                position=(float(dx), float(dy), 0.0),
                cast_shadow=False,
            )
        sc.add_label(
            "/arena/title",
            "four-rooms navigation: stored + live trajectories",
            position=(0.0, h + 0.1, PANEL_HALF),
            anchor="bottom-center",
        )
        self._draw_panels()

    def _draw_panels(self) -> None:
        sc = self.server.scene
        for name, offset, text in (
            ("latents", LATENT_OFFSET, "trajectory-encoder latents e_phi(tau)"),
            ("commands", COMMAND_OFFSET, "commands x_t (128-D), PCA"),
        ):
            sc.add_box(
                f"/{name}/frame",
                color=(150, 150, 150),
                dimensions=(2 * PANEL_HALF,) * 3,
                wireframe=True,
                position=tuple(float(v) for v in offset),
            )
            sc.add_label(
                f"/{name}/title",
                text,
                anchor="bottom-center",
                position=tuple(float(v) for v in offset + [0, PANEL_HALF, PANEL_HALF]),
            )

    def _draw_history(self) -> None:
        if self.cfg.domain != "nav":
            return
        n = int(self._n_draw.value)
        eps = self.episodes[-n:] if n > 0 else []
        pts, cols = scene.trajectories_segments(
            eps,
            colour_by=str(self._colour_by.value),
            time_as_height=0.6 if self._time_height.value else 0.0,
        )
        if len(pts):
            self.server.scene.add_line_segments(
                "/arena/history",
                points=pts + np.float32([0, 0, 0.004]),
                colors=cols,
                thickness=1.5,
                thickness_units="screen",
            )
        else:
            self.server.scene.remove_by_name("/arena/history")

    def _draw_live(self, force: bool = False) -> None:
        if self.cfg.domain != "nav":
            return
        snap: FeedSnapshot = self.feed.snapshot()
        if not force and snap.version == self._feed_version:
            return
        self._feed_version = snap.version
        tracks = {
            f"feed-{k}": (goal, np.asarray(points, np.float32), done, success)
            for k, (goal, points, done, success) in snap.tracks.items()
            if points
        }
        for k, (goal, path) in self._open_tracks.items():
            tracks.setdefault(k, (goal, path, False, None))
        sc = self.server.scene
        live_names = set()
        for k, (goal, path, done, success) in tracks.items():
            name = f"/arena/live/{k}"
            live_names.add(name)
            colour = (
                (20, 20, 20)
                if not done
                else tuple(
                    int(c) for c in (scene.SUCCESS_COLOUR if success else scene.FAILURE_COLOUR)
                )
            )
            segs = scene.path_segments(path, 0.012)
            if len(segs):
                sc.add_line_segments(
                    f"{name}/path",
                    points=segs,
                    colors=colour,
                    thickness=4.0,
                    thickness_units="screen",
                )
            x, y = (float(v) for v in path[-1][:2])
            sc.add_icosphere(
                f"{name}/agent", radius=0.025, color=(30, 30, 200), position=(x, y, 0.025)
            )
            if goal is not None:
                gx, gy = (float(v) for v in nav.GOALS[goal])
                sc.add_line_segments(
                    f"{name}/intent",
                    points=np.float32([[[x, y, 0.03], [gx, gy, 0.03]]]),
                    colors=(44, 160, 44),
                    thickness=1.0,
                    thickness_units="screen",
                )
        for name in self._live_names - live_names:  # tracks that vanished from feed and store
            for child in ("path", "agent", "intent"):
                sc.remove_by_name(f"{name}/{child}")
        self._live_names = live_names
        self._n_live = len(tracks)
        if snap.latencies_ms:
            self._draw_latency(np.array(snap.latencies_ms, np.float64), live=True)

    def _draw_latents(self) -> None:
        if self.agent is None:
            self._latent_note.content = (
                "*No `--ckpt` given: start the monitor with an ORBIT checkpoint "
                "to embed episodes with its trajectory encoder.*"
            )
            return
        if self._latents is None or len(self._latents) == 0:
            self._latent_note.content = "*No episodes yet.*"
            return
        lat = self._latents
        k = lat.shape[1]
        pts = scene.fit_into_cube(lat if k <= 3 else scene.pca(lat, 3)[0], PANEL_HALF * 0.9)
        if str(self._latent_colour.value) == "success":
            cols = np.where(
                np.array([e.success for e in self.episodes])[:, None],
                scene.SUCCESS_COLOUR,
                scene.FAILURE_COLOUR,
            )
        else:
            cols = scene.GOAL_COLOURS[
                np.array([e.goal for e in self.episodes]) % len(scene.GOAL_COLOURS)
            ]
        self.server.scene.add_point_cloud(
            "/latents/points",
            points=pts + LATENT_OFFSET,
            colors=cols.astype(np.uint8),
            point_size=0.035,
            point_shape="circle",
        )
        variant = self.agent.cfg.variant
        self._latent_note.content = (
            f"Latents: {len(lat)} episodes, k = {k} "
            f"({'shown directly' if k <= 3 else 'PCA to 3-D'}); ORBIT variant "
            f"`{variant}`; colour = {self._latent_colour.value} "
            "(goal: tab10 by index; success: green / red)."
        )

    def _draw_commands(self) -> None:
        x, g = scene.command_points(self.episodes, self.cfg.max_command_points)
        if len(x) < 4:
            self._command_note.content = "*Not enough commands for a projection yet.*"
            return
        dims = 2 if str(self._pca_dims.value) == "2-D" else 3
        proj, ratio = scene.pca(x, dims)
        pts = scene.fit_into_cube(proj, PANEL_HALF * 0.9) + COMMAND_OFFSET  # 2-D: the z = 0 plane
        cols = scene.GOAL_COLOURS[g % len(scene.GOAL_COLOURS)]
        self.server.scene.add_point_cloud(
            "/commands/points", points=pts, colors=cols, point_size=0.015, point_shape="circle"
        )
        self._command_note.content = (
            f"Commands: {len(x)} of the stored x_t, PCA to {dims}-D, explained variance "
            + ", ".join(f"{r:.0%}" for r in ratio)
            + "; colour = intended goal."
        )

    def _draw_plots(self) -> None:
        from viser import uplot

        kinds = sorted({str(e.meta.get("interface_kind", "?")) for e in self.episodes})
        if not kinds:
            return
        per_kind = {
            k: [e.success for e in self.episodes if str(e.meta.get("interface_kind")) == k]
            for k in kinds
        }
        n = max(len(v) for v in per_kind.values())
        x = np.arange(1, n + 1, dtype=np.float64)
        ys, series = [], [uplot.Series(label="episode")]
        for k in kinds:
            r = np.full(n, np.nan)
            rs = scene.rolling_success(per_kind[k], 10)
            r[: len(rs)] = rs
            ys.append(r)
            colour = scene.INTERFACE_COLOURS.get(k, (31, 119, 180))
            series.append(uplot.Series(label=f"{k} (rolling 10)", stroke=f"rgb{colour}", width=2))
        data = (x, *ys)
        if self._success_plot is None:
            with self._plot_folder:
                self._success_plot = self.server.gui.add_uplot(
                    data=data,
                    series=tuple(series),
                    title="success rate per episode (recent store)",
                    scales={
                        "x": uplot.Scale(time=False),
                        "y": uplot.Scale(auto=False, range=(0.0, 1.0)),
                    },
                    aspect=1.6,
                )
        else:
            self._success_plot.data = data
            self._success_plot.series = tuple(series)
        if not self.feed.snapshot().latencies_ms:
            # Stored timing: wall time per step of live-recorded episodes, else (simulated
            # studies) the fine-tuning update time each ORBIT episode records.
            lat = [scene.step_duration_ms(e) for e in self.episodes]
            pairs = [(i + 1.0, v) for i, v in enumerate(lat) if v]
            label = "stored wall time per step (ms)"
            if not pairs:
                pairs = [
                    (i + 1.0, 1000.0 * float(e.meta["update_s"]))
                    for i, e in enumerate(self.episodes)
                    if e.meta.get("update_s") is not None
                ]
                label = "fine-tuning update per episode (ms)"
            if pairs:
                self._draw_latency(np.array(pairs, np.float64), live=False, label=label)

    def _draw_latency(self, pairs: np.ndarray, live: bool, label: str = "") -> None:
        from viser import uplot

        data = (pairs[:, 0].astype(np.float64), pairs[:, 1].astype(np.float64))
        label = "live step latency: interface act (ms)" if live else label
        series = (
            uplot.Series(label="s since start" if live else "episode"),
            uplot.Series(label=label, stroke="rgb(31, 119, 180)", width=1.5),
        )
        if self._latency_plot is None:
            with self._plot_folder:
                self._latency_plot = self.server.gui.add_uplot(
                    data=data,
                    series=series,
                    aspect=1.6,
                    title="latency",
                    scales={"x": uplot.Scale(time=False), "y": uplot.Scale(auto=True)},
                )
        else:
            self._latency_plot.data = data
            self._latency_plot.series = series

    def _draw_guard(self) -> None:
        self._guard_note.content = guard_markdown(self.store.policy_events())

    def _draw_summary(self) -> None:
        kinds: dict[str, list[bool]] = {}
        for e in self.episodes:
            kinds.setdefault(str(e.meta.get("interface_kind", "?")), []).append(bool(e.success))
        lines = [
            f"**ORBIT monitor** · store `{self.store.display_url}`",
            "",
            f"{len(self.episodes)} recent complete `{self.cfg.domain}` episodes "
            f"(newest id {self._last_id}); live tracks: {self._n_live}",
            "",
        ]
        for k, s in sorted(kinds.items()):
            lines.append(
                f"- {k}: {len(s)} episodes, success {np.mean(s):.0%} "
                f"(last 10: {np.mean(s[-10:]):.0%})"
            )
        self._summary.content = "\n".join(lines)


GUARD_EVENTS_SHOWN = 8
"""Newest guard events listed in the side panel."""


def guard_markdown(events: list[dict]) -> str:
    """The side panel's text for the store's policy events (newest first)."""
    if not events:
        return "no swap back yet: fine-tuning has not fallen clearly below its best"
    lines = [f"{len(events)} swap(s) back; newest first:", ""]
    for e in reversed(events[-GUARD_EVENTS_SHOWN:]):
        d = e.get("details") or {}
        who = e.get("participant_label") or f"participant {e['participant_id']}"
        what = "swap back + freeze" if e["kind"] == "freeze" else "swap back"
        lines.append(
            f"- **{who}**: {what} at online episode {e['online_episode']} "
            f"({d.get('window_successes')}/{d.get('window_episodes')} vs best "
            f"{d.get('champion_successes')}/{d.get('champion_episodes')}, "
            f"p = {float(d.get('p_value', float('nan'))):.1e})"
        )
    return "\n".join(lines)


def start_monitor(
    db_url: str,
    port: int = 8080,
    host: str = "127.0.0.1",
    ckpt: Path | None = None,
    feed: LiveFeed | None = None,
    **kw,
) -> Monitor:
    """Start a monitor in background threads (for the server process); returns it (call .stop())."""
    return Monitor(
        MonitorConfig(db_url=db_url, host=host, port=port, ckpt=ckpt, **kw), feed=feed
    ).start()
