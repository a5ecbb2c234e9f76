"""Wall time of a full paper-scale navigation pretraining, through the real CLI.

    .venv/bin/python benchmarks/time_paper_pretrain.py --threads 2
        --out results/train/paper_scale_nav.json

Runs `orbit collect` (the paper's offline data: 10 directional interfaces x 100 episodes),
`orbit pretrain --scale paper` (50K e_phi / 200K IQL / 200K policy steps, appendix B) and
`orbit evaluate` (500 episodes) in a scratch folder, and writes one JSON object: the wall
time of each command, the time each training stage took (from the loss log's clock), the
machine's load, and the checkpoint's success rate. Takes ~30 min on 2 cores; nothing else
should run meanwhile.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ORBIT = str(Path(sys.executable).with_name("orbit"))


def run(args: list[str], threads: int) -> tuple[float, str]:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    t0 = time.perf_counter()
    out = subprocess.run([ORBIT, *args], env=env, check=True, capture_output=True, text=True).stdout
    return round(time.perf_counter() - t0, 1), out


def stage_minutes(log: Path) -> dict[str, float]:
    """Minutes from the end of the previous stage to the last log line of each stage."""
    last: dict[str, float] = {}
    for line in log.read_text().splitlines():
        rec = json.loads(line)
        last[rec["stage"]] = rec["time_s"]
    out, prev = {}, 0.0
    for stage, t in last.items():
        out[stage] = round((t - prev) / 60, 2)
        prev = t
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale", default="paper", help="paper; tiny for a smoke check of this script")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db, ckpt = Path(tmp) / "nav.db", Path(tmp) / "orbit_nav_paper.pt"
        collect_s, _ = run(
            [
                "collect",
                "--domain",
                "nav",
                "--interfaces",
                "10",
                "--episodes-per-interface",
                "100",
                "--db",
                str(db),
                "--seed",
                str(args.seed),
            ],
            args.threads,
        )
        load_before = os.getloadavg()
        pretrain_s, _ = run(
            [
                "pretrain",
                "--db",
                str(db),
                "--domain",
                "nav",
                "--out",
                str(ckpt),
                "--scale",
                args.scale,
                "--seed",
                str(args.seed),
                "--threads",
                str(args.threads),
            ],
            args.threads,
        )
        load_after = os.getloadavg()
        stages = stage_minutes(ckpt.with_suffix(".jsonl"))
        eval_s, ev = run(
            ["evaluate", "--ckpt", str(ckpt), "--episodes", "500", "--seed", "0", "--json"],
            args.threads,
        )
    result = {
        "command": " ".join(
            [
                "python",
                "benchmarks/time_paper_pretrain.py",
                "--threads",
                str(args.threads),
                "--scale",
                args.scale,
                "--out",
                str(args.out),
            ]
        ),
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip(),
        "scale": args.scale,
        "threads": args.threads,
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15_before_after": [
            [round(x, 2) for x in load] for load in (load_before, load_after)
        ],
        "collect_s": collect_s,
        "pretrain_wall_min": round(pretrain_s / 60, 2),
        "pretrain_stage_min": stages,
        "evaluate_s": eval_s,
        "evaluation": json.loads(ev),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
