"""Episode store throughput: episodes/s written, steps/s loaded, live per-step appends/s.

    .venv/bin/python benchmarks/bench_store.py                      # SQLite file in a temp dir
    .venv/bin/python benchmarks/bench_store.py --postgres           # $ORBIT_TEST_POSTGRES_URL
    .venv/bin/python benchmarks/bench_store.py --episodes 1000 --steps 100 --json

Episodes are navigation-shaped (2-D state, 128-D float32 command, T steps each) with random
contents; write speed does not depend on the values. Each write is one transaction
(`add_episode`), as in collection and in the live server.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from interface.dataset import Episode
from studies.store import EpisodeStore


def make_episodes(n: int, steps: int, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s = rng.uniform(-0.6, 0.6, size=(steps + 1, 2)).astype(np.float32)
        r = np.zeros(steps, np.float32)
        r[-1] = 1.0
        out.append(
            Episode(
                "nav",
                int(rng.integers(4)),
                s[:-1],
                s[1:],
                np.maximum(rng.normal(size=(steps, 128)), 0).astype(np.float32),
                rng.integers(0, 4, steps),
                r,
                True,
                {"seed": i, "interface_kind": "directional", "interface_version": "1"},
            )
        )
    return out


def bench(url: str, n_episodes: int, steps: int, repeats: int) -> dict:
    episodes = make_episodes(n_episodes, steps)
    store = EpisodeStore(url)
    sid = store.start_session(store.add_participant("simulated", "bench"), "offline", "directional")

    t0 = time.perf_counter()
    for e in episodes:
        store.add_episode(e, sid)
    write_s = time.perf_counter() - t0

    load_times, iter_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ds = store.load_dataset("nav")
        load_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        n_iter = sum(e.length for e in store.iter_episodes("nav"))
        iter_times.append(time.perf_counter() - t0)
    assert ds.n_steps == n_episodes * steps == n_iter

    # the live server's path: one transaction per step
    n_live = 200
    eid = store.open_episode(sid, "nav", 0, 2, 128)
    e = episodes[0]
    t0 = time.perf_counter()
    for t in range(n_live):
        k = t % steps
        store.append_step(
            eid,
            t,
            e.states[k],
            e.next_states[k],
            e.commands[k],
            int(e.actions[k]),
            float(e.rewards[k]),
        )
    live_s = time.perf_counter() - t0
    store.finish_episode(eid, success=False)

    path = store.file_path
    store.close()
    load_s, iter_s = statistics.median(load_times), statistics.median(iter_times)
    total_steps = n_episodes * steps
    return {
        "store": url.split("?")[0] if "://" in url else "sqlite file " + Path(url).name,
        "load_average_1min": round(os.getloadavg()[0], 2),  # the machine is shared: context
        "episodes": n_episodes,
        "steps_per_episode": steps,
        "write_s": round(write_s, 3),
        "episodes_written_per_s": round(n_episodes / write_s, 1),
        "steps_written_per_s": round(total_steps / write_s),
        "load_dataset_s": round(load_s, 3),
        "steps_loaded_per_s": round(total_steps / load_s),
        "iter_episodes_steps_per_s": round(total_steps / iter_s),
        "live_append_step_ms": round(1000 * live_s / n_live, 3),
        "file_size_mb": round(path.stat().st_size / 2**20, 2) if path else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100, help="steps per episode")
    ap.add_argument("--repeats", type=int, default=3, help="loads timed (median reported)")
    ap.add_argument("--url", default=None, help="SQLAlchemy URL (default: a temp SQLite file)")
    ap.add_argument("--postgres", action="store_true", help="use $ORBIT_TEST_POSTGRES_URL")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    cleanup = None
    if args.postgres:
        import sqlalchemy as sa

        from studies.store import normalize_url

        base = os.environ.get("ORBIT_TEST_POSTGRES_URL")
        if not base:
            raise SystemExit(
                "--postgres needs ORBIT_TEST_POSTGRES_URL (bash scripts/start-postgres.sh)"
            )
        schema = f"bench_{uuid.uuid4().hex[:8]}"
        engine = sa.create_engine(normalize_url(base), isolation_level="AUTOCOMMIT")
        with engine.connect() as c:
            c.execute(sa.text(f'create schema "{schema}"'))
        url = (
            sa.engine.make_url(normalize_url(base))
            .update_query_dict({"options": f"-csearch_path={schema}"})
            .render_as_string(hide_password=False)
        )

        def cleanup() -> None:
            with engine.connect() as c:
                c.execute(sa.text(f'drop schema "{schema}" cascade'))
            engine.dispose()

    tmp = tempfile.TemporaryDirectory()
    if not args.postgres:
        url = args.url or str(Path(tmp.name) / "bench.db")
    try:
        res = bench(url, args.episodes, args.steps, args.repeats)
    finally:
        if cleanup:
            cleanup()
        tmp.cleanup()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v}")


if __name__ == "__main__":
    main()
