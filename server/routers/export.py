"""Export one study as plain files (a zip): JSON, NPZ and CSV.

study.json         protocol, participants (code, order), sessions, calibrations, counts
episodes.npz       TrajectoryDataset.save_npz of the complete episodes (what `orbit pretrain` reads)
episodes.csv       one row per episode (complete and aborted)
steps.csv          one row per step: episode_id, t, state_0..state_{d-1}, next_state_0..,
                   action, reward, x0..x127 (every state dimension: nav 2 (x, y), pushing 4,
                   lander 8); floats with 9 significant digits: every float32 reads back exactly
calibrations.npz   per calibration: features (N,128), targets_xy (N,2), labels (N,)
surveys.csv        one row per answer

The zip is written to a file as the episodes stream from the store (no CSV text or zip
bytes held in memory), by a child process with its own store connection (`export_in_child`:
formatting 30 000 steps is seconds of CPU that would hold the server's GIL, and its memory
is given back when the child exits); the router runs one export at a time, waits for it on
the export thread (never the db thread the live sessions write through), and streams the
file back.

    ORBIT_EXPORT_DB_URL=sqlite:///orbit.db python -m server.routers.export --study-id 1 --out x.zip
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from interface.dataset import TrajectoryDataset


def _csv(rows: list[dict[str, Any]], fields: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return buf.getvalue()


def _empty_dataset(domain: str) -> TrajectoryDataset:
    """A TrajectoryDataset of zero episodes with the domain's state and command sizes."""
    from gaze.featurizers import FEATURE_DIM
    from interface.domains import make_domain

    sd = int(np.asarray(make_domain(domain).reset(np.random.default_rng(0))).shape[-1])
    return TrajectoryDataset(
        domain=domain,
        states=np.zeros((0, 0, sd), np.float32),
        next_states=np.zeros((0, 0, sd), np.float32),
        commands=np.zeros((0, 0, FEATURE_DIM), np.float32),
        actions=np.zeros((0, 0), np.int64),
        rewards=np.zeros((0, 0), np.float32),
        lengths=np.zeros(0, np.int64),
        success=np.zeros(0, bool),
        goals=np.zeros(0, np.int64),
        meta=[],
    )


def export_study_zip(ctx: Any, study_id: int) -> bytes:
    """Blocking: the study's rows as a zip archive (bytes; `write_study_zip` streams to a file)."""
    fd, name = tempfile.mkstemp(suffix=".zip")
    os.close(fd)
    try:
        write_study_zip(ctx, study_id, Path(name))
        return Path(name).read_bytes()
    finally:
        os.unlink(name)


def write_study_zip(ctx: Any, study_id: int, out: Path) -> None:
    """Blocking: write the study's rows as a zip archive to `out`, streaming the steps."""
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        _write_zip(ctx, study_id, z)


DB_URL_ENV = "ORBIT_EXPORT_DB_URL"
"""The export child's database URL (the environment, not argv: it may hold a password)."""


def export_in_child(db_url: str, study_id: int, out: Path, timeout_s: float = 3600.0) -> None:
    """Blocking: write the export zip with `python -m server.routers.export` (a nice'd child
    process). Raises RuntimeError with the child's last output line when it fails."""
    cmd = [sys.executable, "-m", "server.routers.export", "--study-id", str(study_id)]
    cmd += ["--out", str(out)]
    if os.name == "posix" and Path("/usr/bin/nice").exists():
        cmd = ["/usr/bin/nice", "-n", "5", *cmd]
    res = subprocess.run(
        cmd,
        env={**os.environ, DB_URL_ENV: db_url},
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if res.returncode != 0:
        last = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"export failed ({res.returncode}): {last[0][:300]}")


def main(argv: list[str] | None = None) -> int:
    import argparse
    from types import SimpleNamespace

    from server.live.records import StudyRecords
    from studies.store import EpisodeStore

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--study-id", type=int, required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    url = os.environ.get(DB_URL_ENV)
    if not url:
        ap.error(f"set {DB_URL_ENV}")
    with EpisodeStore(url) as store:
        write_study_zip(
            SimpleNamespace(store=store, records=StudyRecords(store)), a.study_id, Path(a.out)
        )
    return 0


def _write_zip(ctx: Any, study_id: int, z: zipfile.ZipFile) -> None:
    records, store = ctx.records, ctx.store
    study = records.study(study_id)
    parts = records.participants(study_id)
    sessions = []
    for p in parts:
        for s in records.session_summaries(p.participant_id):
            sessions.append({**s, "participant": p.code, "participant_id": p.participant_id})
    sids = [s["session_id"] for s in sessions]

    ep_rows: list[dict[str, Any]] = []
    complete: list[Any] = []
    n_steps = 0
    # steps.csv is written row by row while the episodes stream from the store (chunks of 256)
    with z.open("steps.csv", "w", force_zip64=True) as raw:
        text = io.TextIOWrapper(raw, encoding="utf-8", newline="")
        sw = csv.writer(text)
        header_done = False
        episodes = store.iter_episodes(None, session_ids=sids, status=None) if sids else iter(())
        for e in episodes:
            if not header_done:
                # A study has one domain, so the first episode's sizes fit every row.
                _steps_header(sw, e.states.shape[1], e.commands.shape[1])
                header_done = True
            m = e.meta
            ep_rows.append(
                {
                    "episode_id": m["episode_id"],
                    "session_id": m["session_id"],
                    "participant_id": m["participant_id"],
                    "phase": m["phase"],
                    "status": m["status"],
                    "goal": e.goal,
                    "success": int(e.success),
                    "length": e.length,
                    "interface_kind": m["interface_kind"],
                    "interface_version": m["interface_version"],
                    "seed": m["seed"],
                    "started_at": m["started_at"],
                    "ended_at": m["ended_at"],
                }
            )
            n_steps += int(e.length)
            _write_steps(text, m["episode_id"], e)
            if m.get("status") == "complete":
                complete.append(e)
        if not header_done:
            _steps_header(sw, 2, 128)
        text.flush()
        text.detach()

    surveys, cal_arrays, cal_meta = [], {}, []
    for s in sessions:
        for r in store.survey_responses(s["session_id"]):
            surveys.append(
                {
                    "session_id": s["session_id"],
                    "participant": s["participant"],
                    "phase": s["phase"],
                    **{k: r.get(k) for k in ("item", "value", "text", "created_at")},
                }
            )
        for c in store.calibrations(s["session_id"]):
            cal_arrays[f"cal{c.id}_features"] = c.features
            if c.targets_xy is not None:
                cal_arrays[f"cal{c.id}_targets_xy"] = c.targets_xy
            if c.target_labels is not None:
                cal_arrays[f"cal{c.id}_labels"] = c.target_labels
            cal_meta.append(
                {
                    "calibration_id": c.id,
                    "session_id": c.session_id,
                    "participant": s["participant"],
                    "n_samples": int(len(c.features)),
                    "created_at": c.created_at.isoformat(),
                }
            )

    summary = {
        "study": {"id": study["id"], "name": study["name"], "created_at": study["created_at"]},
        "protocol": study["protocol"],
        "participants": [
            {
                "participant_id": p.participant_id,
                "code": p.code,
                "index": p.index,
                "order": list(p.order),
            }
            for p in parts
        ],
        "sessions": sessions,
        "calibrations": cal_meta,
        "counts": {
            "episodes": len(ep_rows),
            "complete": sum(r["status"] == "complete" for r in ep_rows),
            "steps": n_steps,
            "survey_answers": len(surveys),
        },
    }
    z.writestr("study.json", json.dumps(summary, indent=2, default=str))
    z.writestr("episodes.csv", _csv(ep_rows, list(ep_rows[0]) if ep_rows else ["episode_id"]))
    z.writestr(
        "surveys.csv",
        _csv(
            surveys, ["session_id", "participant", "phase", "item", "value", "text", "created_at"]
        ),
    )
    with z.open("episodes.npz", "w", force_zip64=True) as f:
        if complete:
            TrajectoryDataset.from_episodes(complete).save_npz(f)
        else:  # always there (the README lists it): the same arrays with zero episodes
            _empty_dataset(study["protocol"].get("domain", "nav")).save_npz(f)
    with z.open("calibrations.npz", "w", force_zip64=True) as f:
        np.savez_compressed(f, **cal_arrays)


def _write_steps(text: Any, episode_id: int, e: Any) -> None:
    """The episode's rows of steps.csv: one %-format per row over a float64 block. %.9g
    (C printf, as f"{v:.9g}") is the shortest fixed width that round-trips every float32."""
    n = int(e.length)
    if n == 0:
        return
    cd = int(e.commands.shape[1])
    sd = int(e.states.shape[1])  # every state dimension (nav 2, pushing 4, lander 8)
    block = np.empty((n, 4 + 2 * sd + cd), np.float64)
    block[:, 0] = episode_id
    block[:, 1] = np.arange(n)
    block[:, 2 : 2 + sd] = np.asarray(e.states, np.float64)[:n]
    block[:, 2 + sd : 2 + 2 * sd] = np.asarray(e.next_states, np.float64)[:n]
    block[:, 2 + 2 * sd] = np.asarray(e.actions)[:n]
    block[:, 3 + 2 * sd] = np.asarray(e.rewards, np.float64)[:n]
    block[:, 4 + 2 * sd :] = np.asarray(e.commands, np.float64)[:n]
    fmt = "%d,%d," + ",".join(["%.9g"] * (2 * sd)) + ",%d,%.9g" + ",%.9g" * cd + "\r\n"
    text.write("".join(fmt % tuple(row) for row in block.tolist()))


def _steps_header(sw: Any, sd: int, cd: int) -> None:
    sw.writerow(
        ["episode_id", "t"]
        + [f"state_{i}" for i in range(sd)]
        + [f"next_state_{i}" for i in range(sd)]
        + ["action", "reward"]
        + [f"x{i}" for i in range(cd)]
    )


if __name__ == "__main__":
    raise SystemExit(main())
