"""Regenerate every figure in results/directional/ (JSON per measurement + RESULTS.md).

Run from the repository root:  OMP_NUM_THREADS=1 .venv/bin/python
results/directional/make_results.py
Each JSON is exactly what `orbit evaluate ... --json` prints for the command stored in it.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from interface.evaluation import run_evaluation  # noqa: E402
from interface.users import list_participants  # noqa: E402

OUT = Path(__file__).resolve().parent
SEEDS = [0, 1, 2]
VAL = "validation"  # these files were made before the test stream existed: their draws, and the
# step-length sweep that chose the domain, are the validation stream (interface/streams.py)


def save(name: str, command: str, res: dict) -> dict:
    res = {"command": command, **res}
    (OUT / f"{name}.json").write_text(json.dumps(res, indent=2) + "\n")
    print(
        f"{name}: success {res['success_rate']:.3f} +- {res['success_rate_std']:.3f}, "
        f"length {res['mean_length']:.1f} ({res['wall_time_s']:.1f} s)",
        flush=True,
    )
    return res


def time_nav_rollout() -> tuple[float, int]:
    """Best-of-3 wall time of one 500-episode batched nav rollout (calibration excluded)."""
    import numpy as np

    from interface.directional import DirectionalInterface
    from interface.rollout import rollout
    from interface.users import SimulatedUser

    user = SimulatedUser("nav")
    iface = DirectionalInterface.calibrate("nav", user, np.random.default_rng(0))
    best, steps = float("inf"), 0
    for _ in range(3):
        t = time.perf_counter()
        eps = rollout("nav", iface, user, 500, np.random.default_rng(0))
        best = min(best, time.perf_counter() - t)
        steps = sum(e.length for e in eps)
    return best, steps


def main() -> None:
    t0 = time.time()
    seeds = " ".join(f"--seed {s}" for s in SEEDS)
    nav = save(
        "nav_directional",
        f"orbit evaluate --interface directional --domain nav --episodes 500 "
        f"{seeds} --stream validation --json",
        run_evaluation("nav", "directional", 500, SEEDS, stream=VAL),
    )
    nav10 = save(
        "nav_directional_10seeds",
        "orbit evaluate --interface directional --domain nav --episodes 500 "
        + " ".join(f"--seed {s}" for s in range(10))
        + " --stream validation --json",
        run_evaluation("nav", "directional", 500, list(range(10)), stream=VAL),
    )
    recorded = {}
    for p in list_participants():
        recorded[p] = save(
            f"nav_recorded_P{p}",
            "orbit evaluate --interface directional --domain nav --user recorded --participant "
            f"{p} "
            f"--episodes 500 "
            f"{seeds} --stream validation --json",
            run_evaluation(
                "nav", "directional", 500, SEEDS, user="recorded", participant=p, stream=VAL
            ),
        )
    pushing = save(
        "pushing_directional",
        f"orbit evaluate --interface directional --domain pushing --episodes 500 "
        f"{seeds} --stream validation --json",
        run_evaluation("pushing", "directional", 500, SEEDS, stream=VAL),
    )
    pushing_rec = {}
    for p in list_participants():
        pushing_rec[p] = save(
            f"pushing_recorded_P{p}",
            f"orbit evaluate --interface directional --domain pushing --user recorded "
            f"--participant {p} --episodes 100 --seed 0 --stream validation --json",
            run_evaluation(
                "pushing", "directional", 100, [0], user="recorded", participant=p, stream=VAL
            ),
        )
    lander = save(
        "lander_directional",
        f"orbit evaluate --interface directional --domain lander --episodes 500 "
        f"{seeds} --stream validation --json",
        run_evaluation("lander", "directional", 500, SEEDS, stream=VAL),
    )
    # The sweep that chose the navigation step length and success radius (10 seeds x 500).
    sweep = []
    for step in (0.025, 0.03, 0.04, 0.05, 0.06):
        for radius in (0.05, 0.06, 0.07, 0.1):
            r = run_evaluation(
                "nav",
                "directional",
                500,
                list(range(10)),
                domain_kw={"step_length": step, "success_radius": radius},
                stream=VAL,
            )
            sweep.append(
                {
                    "step_length": step,
                    "success_radius": radius,
                    "success_rate": r["success_rate"],
                    "mean_length": r["mean_length"],
                }
            )
            print(
                f"sweep step {step} radius {radius}: {r['success_rate']:.3f} "
                f"{r['mean_length']:.1f}",
                flush=True,
            )
    # Selection rule: squared distance to the paper in units of the paper's std over seeds.
    for c in sweep:
        c["distance_to_paper"] = ((100 * c["success_rate"] - 79.9) / 5.8) ** 2 + (
            (c["mean_length"] - 98) / 8
        ) ** 2
    best = min(sweep, key=lambda c: c["distance_to_paper"])
    from interface.domains.navigation import STEP_LENGTH, SUCCESS_RADIUS

    (OUT / "nav_tuning.json").write_text(
        json.dumps(
            {
                "what": "directional interface, simulated user (sigma 1, lag 0.75, "
                "10 calibration samples/direction), "
                "500 episodes x seeds 0..9 per cell",
                "rule": "minimise ((success% - 79.9) / 5.8)^2 + ((mean_length - 98) / 8)^2 "
                "(paper value and std)",
                "best": best,
                "in_code": {"step_length": STEP_LENGTH, "success_radius": SUCCESS_RADIUS},
                "paper": {"success_rate": 0.799, "mean_length": 98},
                "cells": sweep,
            },
            indent=2,
        )
        + "\n"
    )
    if (best["step_length"], best["success_radius"]) != (STEP_LENGTH, SUCCESS_RADIUS):
        print(
            f"WARNING: best sweep cell {best} differs from the constants in navigation.py",
            flush=True,
        )

    rollout_s, rollout_steps = time_nav_rollout()

    def row(label: str, r: dict, paper: str) -> str:
        return (
            f"| {label} | {100 * r['success_rate']:.1f} ± {100 * r['success_rate_std']:.1f} | "
            f"{r['mean_length']:.1f} ± {r['mean_length_std']:.1f} | {paper} |"
        )

    lines = [
        "# Directional interface: measured figures",
        "",
        "Generated by `results/directional/make_results.py` (do not edit by hand). "
        "± is the std over seeds (per seed: new simulated person / new calibration draw / new "
        "episodes). "
        "Mean length counts timeouts as 200 steps.",
        "",
        "| setting | success % | mean length | paper |",
        "|---|---|---|---|",
        row(
            "nav, simulated (σ 1, lag .75), 500 ep x 3 seeds",
            nav,
            "79.9 ± 5.8 %, 98 ± 8 steps (Table II)",
        ),
        row("nav, simulated, 500 ep x 10 seeds", nav10, ""),
    ]
    for p, r in recorded.items():
        lines.append(
            row(f"nav, recorded gaze P{p} (default session, 20 calib/dir), 500 ep x 3 seeds", r, "")
        )
    mean_rec = sum(r["success_rate"] for r in recorded.values()) / len(recorded)
    lines += [
        f"| nav, recorded gaze, mean over the 8 people | {100 * mean_rec:.1f} | | |",
        row(
            "pushing, simulated (σ .7, lag .5), 500 ep x 3 seeds",
            pushing,
            "57.9 ± 4.8 % (webcam, 1 person)",
        ),
    ]
    for p, r in pushing_rec.items():
        lines.append(row(f"pushing, recorded gaze P{p}, 100 ep x 1 seed", r, ""))
    lines += [
        row(
            "lander, simulated (σ .25, lag .25), 500 ep x 3 seeds",
            lander,
            "66.9 ± 1.8 % (Table III)",
        ),
        "",
        f"Navigation tuning (nav_tuning.json): best cell step {best['step_length']}, radius "
        f"{best['success_radius']} ({100 * best['success_rate']:.1f} %, {best['mean_length']:.1f} "
        "steps over 10 seeds); "
        f"in code: step {STEP_LENGTH}, radius {SUCCESS_RADIUS}.",
        "",
        f"Speed: one batched rollout of 500 nav episodes ({rollout_steps} steps) takes "
        f"{rollout_s:.2f} s (best of 3, after warm-up; shared 2-core machine). "
        f"Total wall time of this script {time.time() - t0:.0f} s.",
        "",
    ]
    (OUT / "RESULTS.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
