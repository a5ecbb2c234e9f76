"""Robustness drills of the live path, full size; each writes a JSON result file.

    python benchmarks/robustness.py fuzz --messages 10000 --out results/robustness/fuzz.json
    python benchmarks/robustness.py disconnects --disconnects 100 --kills 5
        --out results/robustness/disconnects.json

fuzz: malformed WebSocket messages at one participant's session while a well-behaved participant
streams real JPEG face frames next to it (in-process uvicorn on loopback).
disconnects: a scripted study against `orbit serve` (child process): forced TCP drops mid-episode
and kill -9 restarts; checks the store afterwards (server/recording/robustness.py).
Bounded: fixed counts, loopback only, stops by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def machine() -> dict:
    return {
        "cpus": os.cpu_count(),
        "loadavg_1min_at_start": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="drill", required=True)
    f = sub.add_parser("fuzz")
    f.add_argument("--messages", type=int, default=10_000)
    f.add_argument(
        "--big-every", type=int, default=1000, help="a 20 MB frame every this many messages"
    )
    f.add_argument("--seed", type=int, default=0)
    d = sub.add_parser("disconnects")
    d.add_argument("--disconnects", type=int, default=100)
    d.add_argument("--kills", type=int, default=5)
    d.add_argument("--seed", type=int, default=0)
    for p in (f, d):
        p.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from interface.threads import limit_threads

    limit_threads(1)
    from server.recording import robustness as r

    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    info = machine()
    t0 = time.time()
    if a.drill == "fuzz":
        res = r.fuzz(a.messages, seed=a.seed, big_every=a.big_every, log=log)
        cfg = {"messages": a.messages, "big_every": a.big_every, "seed": a.seed}
        res["pass"] = bool(
            res["server_alive"]
            and not res["unanswered"]
            and res["lost_steps"] == 0
            and not res["good"]["errors"]
            and res["integrity_check"] == "ok"
        )
    else:
        res = r.disconnects(a.disconnects, a.kills, seed=a.seed, log=log)
        cfg = {"disconnects": a.disconnects, "kills": a.kills, "seed": a.seed}
        seen = res["completed_seen_by_participant"]
        res["pass"] = bool(
            not res["duplicates"]
            and not seen["missing_episodes"]
            and not seen["episodes_with_wrong_steps"]
            and res["integrity_final"] == "ok"
            and all(x == "ok" for x in res["integrity_after_each_kill"])
            and not res["resume_checks"]["wrong"]
            and res["killed_episodes_kept_as_aborted"]
        )
    info["loadavg_1min_at_end"] = round(os.getloadavg()[0], 2)
    out = {
        "drill": a.drill,
        "command": " ".join(["python", *sys.argv]),
        "config": cfg,
        "machine": info,
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)),
        "result": res,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1, default=str))
    print(json.dumps({"pass": res["pass"], "out": str(a.out)}))


if __name__ == "__main__":
    main()
