"""How well gaze features transfer to a person no decoder has seen, raw or centred on the
person's own calibration (interface/users/recorded.py, CENTERING).

    python scripts/gaze_centering_transfer.py --out results/diagnostics/centering

For each X2T participant k: the project's ridge gaze decoder (interface/directional.py,
GazeEstimator) is fitted on the other seven people's "offline" recordings (every sample, its
target's screen position) and scores k's recorded samples of both sessions: the share whose
decoded position is nearest the target the person looked at (8 targets; chance 12.5 %). The
three feature treatments: raw; each session centred on its calibration centre (what
`--center` does); each session standardised per dimension by its calibration (centre and
scale). No episode is played: this reads recordings only, so no evaluation stream is touched.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from interface.directional import GazeEstimator
from interface.users.recorded import (
    N_TARGETS,
    PACKAGE_GAZE_ROOT,
    calibration_center,
    load_participant,
    nearest_target,
)

TREATMENTS = ("raw", "centered", "standardized")


def session(p: int, name: str, treatment: str) -> tuple[np.ndarray, np.ndarray]:
    """(samples (N, 128), their targets (N,)) of one recording under `treatment`."""
    d = load_participant(PACKAGE_GAZE_ROOT, p, name)
    x = d["obses"].reshape(-1, d["obses"].shape[-1]).astype(np.float64)
    k = np.repeat(d["targets"], d["obses"].shape[1])
    cal, cal_k = d["signals"].astype(np.float64), nearest_target(d["labels"])
    if treatment != "raw":
        x = x - calibration_center(cal, cal_k)
    if treatment == "standardized":
        x = x / np.maximum(cal.std(0), 1e-6)
    return x, k


def positions(k: np.ndarray) -> np.ndarray:
    ang = 2 * np.pi * k / N_TARGETS
    return np.stack([np.cos(ang), np.sin(ang)], 1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--alpha", type=float, default=GazeEstimator.alpha)
    args = ap.parse_args()
    people = list(range(8))
    rows = []
    for t in TREATMENTS:
        data = {(p, s): session(p, s, t) for p in people for s in ("offline", "default")}
        for p in people:
            train = [data[q, "offline"] for q in people if q != p]
            x = np.concatenate([a for a, _ in train])
            k = np.concatenate([b for _, b in train])
            est = GazeEstimator(alpha=args.alpha).fit(x, positions(k))
            row = {"treatment": t, "participant": p}
            for s in ("default", "offline"):
                xs, ks = data[p, s]
                row[s] = float(np.mean(nearest_target(est.predict(xs)) == ks))
            rows.append(row)
    summary = {
        t: {
            s: float(np.mean([r[s] for r in rows if r["treatment"] == t]))
            for s in ("default", "offline")
        }
        for t in TREATMENTS
    }
    args.out.mkdir(parents=True, exist_ok=True)
    res = {
        "command": f"python scripts/gaze_centering_transfer.py --out {args.out}",
        "decoder": f"GazeEstimator(alpha={args.alpha}) on 7 people's offline sessions",
        "rows": rows,
        "mean": summary,
    }
    (args.out / "transfer.json").write_text(json.dumps(res, indent=2) + "\n")
    lines = [
        "| person | " + " | ".join(f"{t} default | {t} offline" for t in TREATMENTS) + " |",
        "|---|" + "---|---|" * len(TREATMENTS),
    ]
    for p in people:
        cells = []
        for t in TREATMENTS:
            r = next(r for r in rows if r["treatment"] == t and r["participant"] == p)
            cells += [f"{100 * r['default']:.1f}", f"{100 * r['offline']:.1f}"]
        lines.append(f"| P{p} | " + " | ".join(cells) + " |")
    cells = [f"**{100 * summary[t][s]:.1f}**" for t in TREATMENTS for s in ("default", "offline")]
    lines.append("| mean | " + " | ".join(cells) + " |")
    (args.out / "transfer.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
