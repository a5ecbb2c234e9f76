"""Cost of the live server's per-tick step append (server/live/session.py `_queue_steps`).

    python benchmarks/live_append.py --participants 8 --hz 5.5 --seconds 20

Simulates N participants' control loops: every tick one 2-D navigation step with a 128-D
command is appended to its open episode through `EpisodeStore.append_steps` on ONE db thread
(as the server does), at the given rate, on a real SQLite file (WAL, synchronous=NORMAL).
Prints the per-append latency (p50/p95/max, ms) and the db thread's busy fraction, i.e. how
much of one core the live writes take; episodes are closed every 60 steps (`end_episode`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--participants", type=int, default=8)
    ap.add_argument("--hz", type=float, default=5.5)
    ap.add_argument("--seconds", type=float, default=20.0)
    a = ap.parse_args()
    from studies.store import EpisodeStore

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp, EpisodeStore(Path(tmp) / "bench.db") as store:
        pid = store.add_participant("human", "bench")
        sid = store.start_session(pid, "A", "directional")
        pool = ThreadPoolExecutor(1)
        eps = [store.open_episode(sid, "nav", 0, 4, 128) for _ in range(a.participants)]
        t_of = [0] * a.participants
        lat: list[float] = []

        def append(k: int, t: int) -> None:
            t0 = time.perf_counter()
            if t == 60:  # episode over: close it, open the next
                store.end_episode(eps[k], "complete", True, last_reward=1.0)
                eps[k] = store.open_episode(sid, "nav", 0, 4, 128)
            else:
                s = rng.standard_normal((1, 4)).astype(np.float32)
                store.append_steps(
                    eps[k],
                    t,
                    s,
                    s,
                    rng.standard_normal((1, 128)).astype(np.float32),
                    np.zeros(1, np.int64),
                    np.zeros(1, np.float32),
                )
            lat.append((time.perf_counter() - t0) * 1000.0)

        period = 1.0 / a.hz
        start = time.perf_counter()
        n_ticks = int(a.seconds * a.hz)
        futs = []
        for i in range(n_ticks):
            while time.perf_counter() < start + i * period:
                time.sleep(0.001)
            for k in range(a.participants):
                futs.append(pool.submit(append, k, t_of[k]))
                t_of[k] = 0 if t_of[k] == 60 else t_of[k] + 1
        for f in futs:
            f.result()
        wall = time.perf_counter() - start
        pool.shutdown()
    x = np.asarray(lat)
    print(
        json.dumps(
            {
                "participants": a.participants,
                "hz": a.hz,
                "appends": len(x),
                "append_ms_p50": round(float(np.percentile(x, 50)), 3),
                "append_ms_p95": round(float(np.percentile(x, 95)), 3),
                "append_ms_max": round(float(x.max()), 3),
                "db_thread_busy_fraction": round(float(x.sum() / 1000.0 / wall), 4),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
