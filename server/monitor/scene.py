"""What the monitor draws, as plain numpy: geometry, trajectories, projections, latents.

Kept apart from viser so it can be tested without a browser. Coordinates: the
navigation arena lies in the z = 0 plane, x right, y up (the domain's own frame);
panels beside it (latents, command projection) are placed by `PanelLayout`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from interface.dataset import Episode
from interface.domains import navigation as nav

GOAL_COLOURS = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
    ],
    np.uint8,
)
"""One colour per goal index (matplotlib's tab10)."""
SUCCESS_COLOUR = np.array([44, 160, 44], np.uint8)
FAILURE_COLOUR = np.array([214, 39, 40], np.uint8)
INTERFACE_COLOURS = {"directional": (127, 127, 127), "orbit": (255, 127, 14)}
"""The paper's colours: gray for the directional interface, orange for ORBIT."""
WALL_HEIGHT = 0.08


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre (3,) and dimensions (3,)."""

    centre: tuple[float, float, float]
    dimensions: tuple[float, float, float]


def wall_boxes(height: float = WALL_HEIGHT) -> list[Box]:
    """The six wall segments as boxes as thick as the capsules (2 * WALL_RADIUS), plus the
    border."""
    out = []
    t = 2 * nav.WALL_RADIUS
    for x1, y1, x2, y2 in nav.WALL_SEGMENTS:
        cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
        dx, dy = abs(x2 - x1) + t, abs(y2 - y1) + t
        out.append(Box((float(cx), float(cy), height / 2), (float(dx), float(dy), height)))
    h, b = nav.ARENA_HALF, 0.01
    for cx, cy, dx, dy in (
        (0, h + b, 2 * h + 4 * b, 2 * b),
        (0, -h - b, 2 * h + 4 * b, 2 * b),
        (h + b, 0, 2 * b, 2 * h),
        (-h - b, 0, 2 * b, 2 * h),
    ):
        out.append(Box((float(cx), float(cy), height / 4), (float(dx), float(dy), height / 2)))
    return out


def goal_positions() -> np.ndarray:
    """(n_goals, 3) goal corners on the floor."""
    g = np.asarray(nav.GOALS, np.float32)
    return np.concatenate([g, np.zeros((len(g), 1), np.float32)], axis=1)


def episode_path(episode: Episode) -> np.ndarray:
    """(T+1, 2) positions s_0 .. s_T of a navigation episode."""
    return np.concatenate([episode.states[:1, :2], episode.next_states[:, :2]], axis=0).astype(
        np.float32
    )


def path_segments(points: np.ndarray, z: float | np.ndarray = 0.0) -> np.ndarray:
    """(T, 2) or (T, 3) points -> (T-1, 2, 3) line segments; z lifts 2-D points (scalar or (T,))."""
    p = np.asarray(points, np.float32)
    if p.ndim != 2 or len(p) < 2:
        return np.zeros((0, 2, 3), np.float32)
    if p.shape[1] == 2:
        zz = np.broadcast_to(np.asarray(z, np.float32), (len(p),))
        p = np.concatenate([p, zz[:, None]], axis=1)
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)


def trajectories_segments(
    episodes: Sequence[Episode], colour_by: str = "success", time_as_height: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """All episodes' paths as one batch of segments with per-segment colours.

    colour_by: "success" (green / red), "goal" (GOAL_COLOURS) or "interface".
    time_as_height > 0 lifts step t to z = time_as_height * t / 200 (a 3-D time axis).
    Returns (S, 2, 3) points and (S, 2, 3) uint8 colours.
    """
    segs, cols = [], []
    for e in episodes:
        path = episode_path(e)
        z = time_as_height * np.arange(len(path)) / max(nav.MAX_STEPS, 1)
        s = path_segments(path, z)
        if colour_by == "goal":
            c = GOAL_COLOURS[e.goal % len(GOAL_COLOURS)]
        elif colour_by == "interface":
            c = np.array(
                INTERFACE_COLOURS.get(str(e.meta.get("interface_kind")), (31, 119, 180)), np.uint8
            )
        else:
            c = SUCCESS_COLOUR if e.success else FAILURE_COLOUR
        segs.append(s)
        cols.append(np.broadcast_to(c, (len(s), 2, 3)))
    if not segs:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    return np.concatenate(segs).astype(np.float32), np.concatenate(cols).astype(np.uint8)


def pca(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Project rows of x (N, D) on their first k principal components.

    Returns (N, k) scores and the (k,) explained-variance ratios. Deterministic:
    each component's sign is fixed so its largest-magnitude loading is positive.
    """
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"PCA needs at least 2 rows of features, got shape {x.shape}")
    xc = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    k = min(k, vt.shape[0])
    vt = vt[:k]
    sign = np.sign(vt[np.arange(k), np.argmax(np.abs(vt), axis=1)])
    sign[sign == 0] = 1.0
    vt = vt * sign[:, None]
    var = s**2
    ratio = var[:k] / var.sum() if var.sum() > 0 else np.zeros(k)
    scores = xc @ vt.T
    if scores.shape[1] < k:
        scores = np.pad(scores, ((0, 0), (0, k - scores.shape[1])))
    return scores.astype(np.float32), ratio.astype(np.float32)


def fit_into_cube(points: np.ndarray, half: float) -> np.ndarray:
    """Scale (N, d) points about their centre so the largest |coordinate| is `half` (d <= 3, padded
    to 3)."""
    p = np.asarray(points, np.float32)
    if len(p) == 0:
        return np.zeros((0, 3), np.float32)
    p = p - (p.max(axis=0) + p.min(axis=0)) / 2
    m = float(np.abs(p).max())
    if m > 0:
        p = p * (half / m)
    if p.shape[1] < 3:
        p = np.pad(p, ((0, 0), (0, 3 - p.shape[1])))
    return p[:, :3].astype(np.float32)


def command_points(
    episodes: Sequence[Episode], max_points: int = 4000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A fixed random subsample of all commands (M, D) and the intended goal of each (M,)."""
    if not episodes:
        return np.zeros((0, 0), np.float32), np.zeros(0, np.int64)
    x = np.concatenate([e.commands for e in episodes], axis=0)
    g = np.concatenate([np.full(e.length, e.goal, np.int64) for e in episodes])
    if len(x) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(x), max_points, replace=False))
        x, g = x[idx], g[idx]
    return x.astype(np.float32), g


def rolling_success(success: Sequence[bool], window: int = 10) -> np.ndarray:
    """Success rate over the trailing `window` episodes (fewer at the start)."""
    s = np.asarray(success, np.float64)
    c = np.concatenate([[0.0], np.cumsum(s)])
    i = np.arange(1, len(s) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / np.maximum(i - lo, 1)


def step_duration_ms(episode: Episode) -> float | None:
    """Mean wall-clock time per step of a stored episode (from its start/end stamps), if known."""
    from datetime import datetime

    a, b = episode.meta.get("started_at"), episode.meta.get("ended_at")
    if not a or not b or episode.length == 0:
        return None
    try:
        dt = (datetime.fromisoformat(str(b)) - datetime.fromisoformat(str(a))).total_seconds()
    except ValueError:
        return None
    return 1000.0 * dt / episode.length if dt >= 0 else None


def episode_latents(agent, episodes: Sequence[Episode], chunk: int = 256) -> np.ndarray:
    """e_phi(tau): the trajectory encoder's mean latent after each whole episode, (N, k).

    Uses ORBIT's own embedding code (interface/orbit/pretrain.py): the encoder reads
    (s_t, x_t) and the user's 0/1 label r_t as in training, and the latent of an
    episode is the mean after its last step, the encoding that conditions Q and V.
    """
    from interface.orbit.data import TrajectoryTensors
    from interface.orbit.pretrain import embed_trajectories, full_embedding

    if getattr(agent, "traj_encoder", None) is None:
        raise ValueError(f"ORBIT variant {agent.cfg.variant!r} has no trajectory encoder")
    if not episodes:
        return np.zeros((0, agent.cfg.latent_dim), np.float32)
    out = []
    for i in range(0, len(episodes), chunk):
        part = list(episodes[i : i + chunk])
        tt = TrajectoryTensors.from_episodes(part, agent.cfg, t_max=max(e.length for e in part))
        out.append(full_embedding(embed_trajectories(agent, tt), tt.lengths).numpy())
    return np.concatenate(out, axis=0).astype(np.float32)
