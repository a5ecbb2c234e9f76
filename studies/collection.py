"""`orbit collect`: the paper's offline data (interface/collection.py) filed in the episode store.

One store session per directional interface, with its calibration samples and its
episodes (one transaction each), under a participant per user: "sim-..." for a simulated
person (command model and projection seed in the label), "x2t-P<k>" for a recorded one.
"""

from __future__ import annotations

import importlib.metadata as md
import platform
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from interface.users.base import User
from interface.users.factory import calibration_samples, make_user
from interface.users.simulated import simulated_intent


@dataclass
class CollectConfig:
    """What `orbit collect` records."""

    domain: str = "nav"
    """Domain registry name (nav, pushing, lander)."""
    db: str = "runs/offline.db"
    """Episode store: a SQLite file path or any SQLAlchemy URL. Existing stores are appended to."""
    interfaces: int = 10
    """Number of directional interfaces, each calibrated with its own seed (paper: 10 nav, 20
    lander)."""
    episodes_per_interface: int = 100
    """Episodes recorded with each interface (paper: 100)."""
    seed: int = 0
    """Offline-data seed (0..9): interface i draws its calibration and its episodes from
    `interface.streams.offline_seed(seed, i)`, the experiments' rule (seed * 1000 + i)."""
    user: str = "scripted"
    """"ppo" (the paper's PPO simulated user), "scripted" (shortest-path intent; "simulated" is
    read as this, its old name), both through the paper's command model, or "recorded" (real X2T
    gaze features)."""
    participants: list[int] = field(default_factory=lambda: [0])
    """Who the users are, cycled over the interfaces: recorded = participant ids recorded under the
    gaze data folder (X2T: 0..7);
    simulated = projection seeds (one fixed random 128x2 projection = one simulated person)."""
    samples_per_direction: int | None = None
    """Calibration samples per screen direction; None = the paper's 10 for simulated users,
    20 for recorded people (X2T recorded 20 per target)."""
    gaze_session: str = "offline"
    """Recorded users only: which X2T recording session to replay (offline | default).
    Offline collection uses the "offline" recording so that "default" stays unseen for
    evaluation."""
    batch: int = 500
    """Episodes rolled out in parallel per interface (numpy-batched domain and user)."""
    phase: str = "offline"
    """Session phase label written to the store."""


def participant_label(domain: str, kind: str, user: User, participant: int) -> str:
    """The label a collection files its user under in the store."""
    intent = simulated_intent(kind)
    if intent is None:
        return f"x2t-P{participant}"
    c = user.config
    tag = "ppo-" if intent == "ppo" else ""  # scripted keeps the labels older stores have
    return f"sim-{tag}{domain}-sigma{c.sigma:g}-lag{c.lag_prob:g}-proj{c.projection_seed}"


def collection_users(cfg: CollectConfig) -> dict[int, tuple[User, str]]:
    """participant -> (user, store label), each user built once."""
    out = {}
    for p in dict.fromkeys(cfg.participants):
        user = make_user(cfg.domain, cfg.user, p, session=cfg.gaze_session)
        out[p] = (user, participant_label(cfg.domain, cfg.user, user, p))
    return out


def run_collection(cfg: CollectConfig, progress: bool = True) -> dict[str, Any]:
    """Record the offline dataset into the store; returns the summary (also what --json prints)."""
    from tqdm import tqdm

    from interface.collection import collect_interfaces
    from interface.domains import DOMAINS
    from interface.rollout import summarize
    from interface.streams import offline_seed
    from studies.store import EpisodeStore

    if cfg.domain not in DOMAINS:
        raise ValueError(f"unknown domain {cfg.domain!r}; known: {sorted(DOMAINS)}")
    if cfg.interfaces < 1 or cfg.episodes_per_interface < 1:
        raise ValueError("--interfaces and --episodes-per-interface must be >= 1")
    if not cfg.participants:
        raise ValueError("give at least one --participant")
    offline_seed(cfg.seed, cfg.interfaces - 1)  # the seed range, checked before any work
    # Build every user before touching the store, so bad input (unknown user kind, missing
    # gaze recordings) fails before anything is written. Users are reset per rollout.
    users = collection_users(cfg)
    if cfg.samples_per_direction is None:
        first = next(iter(users.values()))[0]
        cfg = replace(cfg, samples_per_direction=calibration_samples(first))
    if cfg.samples_per_direction < 1:
        raise ValueError("--samples-per-direction must be >= 1")
    t_start = time.perf_counter()
    rollout_s = write_s = 0.0
    per_interface = []
    all_episodes_summary: list[Any] = []
    collected = collect_interfaces(
        cfg.domain,
        [users[p][0] for p in cfg.participants],
        cfg.interfaces,
        cfg.episodes_per_interface,
        cfg.seed,
        cfg.samples_per_direction,
        batch=cfg.batch,
    )
    with EpisodeStore(cfg.db) as store:
        before = store.counts()
        bar = tqdm(
            total=cfg.interfaces * cfg.episodes_per_interface,
            unit="ep",
            desc=f"collect {cfg.domain}",
            disable=not progress,
            file=sys.stderr,
        )
        for i in range(cfg.interfaces):
            t0 = time.perf_counter()
            c = next(collected)
            t1 = time.perf_counter()
            user, label = users[cfg.participants[i % len(cfg.participants)]]
            pid = store.get_or_add_participant(
                "recorded" if cfg.user == "recorded" else "simulated", label, meta=user.describe()
            )
            sid = store.start_session(
                pid,
                cfg.phase,
                c.interface.kind,
                meta={
                    "seed": c.seed,
                    "interface_index": i,
                    "user": user.describe(),
                    "interface": {"kind": c.interface.kind, "version": c.interface.version},
                    "collect": asdict(cfg),
                },
            )
            cid = store.add_calibration(
                sid,
                c.interface.kind,
                c.interface.to_dict(),
                c.features,
                targets_xy=c.targets_xy,
                target_labels=c.labels,
            )
            for ep in c.episodes:
                store.add_episode(ep, sid)  # one transaction per episode
                bar.update(1)
            store.end_session(sid)
            t2 = time.perf_counter()
            rollout_s += t1 - t0
            write_s += t2 - t1
            s = summarize(c.episodes)
            all_episodes_summary += [(e.success, e.length) for e in c.episodes]
            per_interface.append(
                {
                    "index": i,
                    "seed": c.seed,
                    "participant": label,
                    "participant_id": pid,
                    "session_id": sid,
                    "calibration_id": cid,
                    "success_rate": s["success_rate"],
                    "mean_length": s["mean_length"],
                }
            )
            bar.set_postfix(success=f"{s['success_rate']:.2f}", length=f"{s['mean_length']:.0f}")
        bar.close()
        after = store.counts()
        url, db_path = store.display_url, store.file_path
    wall = time.perf_counter() - t_start
    success = np.array([s for s, _ in all_episodes_summary], bool)
    lengths = np.array([n for _, n in all_episodes_summary], np.int64)
    summary: dict[str, Any] = {
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "versions": {
            "orbit-hmi": md.version("orbit-hmi"),
            "numpy": np.__version__,
            "sqlalchemy": md.version("sqlalchemy"),
            "python": platform.python_version(),
        },
        "config": asdict(cfg),
        "store": url,
        "n_episodes": int(len(lengths)),
        "n_steps": int(lengths.sum()),
        "success_rate": float(success.mean()),
        "mean_length": float(lengths.mean()),
        "wall_time_s": round(wall, 3),
        "rollout_time_s": round(rollout_s, 3),
        "store_write_time_s": round(write_s, 3),
        "episodes_written_per_s": round(len(lengths) / write_s, 1) if write_s else None,
        "rows_added": {k: after[k] - before.get(k, 0) for k in after},
        "rows_total": after,
        "per_interface": per_interface,
    }
    if db_path is not None:  # after close(): the WAL is checkpointed into the file
        summary["file_size_bytes"] = db_path.stat().st_size
        summary["file_size_mb"] = round(db_path.stat().st_size / 2**20, 2)
    return summary
