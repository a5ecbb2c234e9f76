"""Export one study as plain files (a zip): JSON, NPZ and CSV.

study.json         protocol, participants (code, order), sessions, calibrations, counts
episodes.npz       TrajectoryDataset.save_npz of the complete episodes (what `orbit pretrain` reads)
episodes.csv       one row per episode (complete and aborted)
steps.csv          one row per step: episode_id, t, state_0..state_{d-1}, next_state_0..,
                   action, reward, x0..x127 (every state dimension: nav 2 (x, y), pushing 4,
                   lander 8); floats with 9 significant digits: every float32 reads back exactly
calibrations.npz   per calibration: features (N,128), targets_xy (N,2), labels (N,)
surveys.csv        one row per answer
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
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
    """Blocking: the study's rows as a zip archive (bytes)."""
    records, store = ctx.records, ctx.store
    study = records.study(study_id)
    parts = records.participants(study_id)
    sessions = []
    for p in parts:
        for s in records.session_summaries(p.participant_id):
            sessions.append({**s, "participant": p.code, "participant_id": p.participant_id})
    sids = [s["session_id"] for s in sessions]

    episodes = list(store.iter_episodes(None, session_ids=sids, status=None)) if sids else []
    ep_rows, step_lines = [], io.StringIO()
    sw = csv.writer(step_lines)
    cd = episodes[0].commands.shape[1] if episodes else 128
    # A study has one domain, so the first episode's state size fits every row.
    sd = episodes[0].states.shape[1] if episodes else 2
    sw.writerow(
        ["episode_id", "t"]
        + [f"state_{i}" for i in range(sd)]
        + [f"next_state_{i}" for i in range(sd)]
        + ["action", "reward"]
        + [f"x{i}" for i in range(cd)]
    )
    for e in episodes:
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
        for t in range(e.length):
            sw.writerow(
                [
                    m["episode_id"],
                    t,
                    *(f"{v:.9g}" for v in e.states[t]),
                    *(f"{v:.9g}" for v in e.next_states[t]),
                    int(e.actions[t]),
                    f"{e.rewards[t]:.9g}",
                    *(f"{v:.9g}" for v in e.commands[t]),
                ]
            )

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
            "episodes": len(episodes),
            "complete": sum(r["status"] == "complete" for r in ep_rows),
            "steps": int(sum(e.length for e in episodes)),
            "survey_answers": len(surveys),
        },
    }
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("study.json", json.dumps(summary, indent=2, default=str))
        z.writestr("episodes.csv", _csv(ep_rows, list(ep_rows[0]) if ep_rows else ["episode_id"]))
        z.writestr("steps.csv", step_lines.getvalue())
        z.writestr(
            "surveys.csv",
            _csv(
                surveys,
                ["session_id", "participant", "phase", "item", "value", "text", "created_at"],
            ),
        )
        complete = [e for e in episodes if e.meta.get("status") == "complete"]
        npz = io.BytesIO()
        if complete:
            TrajectoryDataset.from_episodes(complete).save_npz(npz)
        else:  # always there (the README lists it): the same arrays with zero episodes
            _empty_dataset(study["protocol"].get("domain", "nav")).save_npz(npz)
        z.writestr("episodes.npz", npz.getvalue())
        cal = io.BytesIO()
        np.savez_compressed(cal, **cal_arrays)
        z.writestr("calibrations.npz", cal.getvalue())
    return buf.getvalue()
