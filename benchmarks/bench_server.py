"""Server-side time per frame with 1 and 8 concurrent participants, and beside a fine-tuning update.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py [--seconds 20]
        [--out results/server/bench.json]

The real server (create_app + uvicorn, loopback, a temporary SQLite file, the real
appearance gaze pipeline) runs in this process; the simulated participants run in a child
process (asyncio + websockets) so that their CPU use is not counted as server time. Each
participant streams real 640x480 JPEG frames of the test face (gaze.testing) at up to 15
frames/s with one frame in flight, like the page, through calibration and then
back-to-back directional episodes.

Measured on the server (all frames of the measurement window, pooled over participants):

- ``frame_ms``: receive -> features ready (decode + face tracking + features, including
  any wait for a pool thread): the server time of one frame;
- ``tick_ms``: one control tick (interface.act + environment step) on the newest features;
- ``receive_to_action_ms``: per action, frame_ms of the frame whose features it used plus
  its tick_ms, i.e. the server's path from bytes to action (the wait for the next
  fixed-rate tick, up to 1/control_hz, is by design and reported apart as
  ``features_age_at_tick_ms``);
- ``loop_lag_ms``: how late a 10 ms asyncio sleep wakes up (is the event loop blocked?).

With the most participants (or at every count, --finetune-at all), measurement windows
alternate between no fine-tuning and ORBIT FineTuner updates (n = m = 20 gradient steps each,
on the offline data of a small pretrained agent) running back to back in the server's own
fine-tuning worker, so both kinds of window see the same (shared, varying) machine load; each
kind is pooled over its windows.

The capacity curve (results/server/capacity.json and .png):

    .venv/bin/python benchmarks/bench_server.py --participants 1 4 8 16 24 32 \
        --finetune-at all --out results/server/capacity.json --plot results/server/capacity.png

adds `capacity`: the most participants whose receive-to-action p95 (and frame p95) stayed
under 25 ms, with and without fine-tuning. `--frame-processes N` serves with N gaze worker
processes (settings.frame_processes); their CPU counts in the server's. `client_cores_busy` is
the simulated participants' process, which shares the machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TOKEN = "bench-token-0123456789"
FPS = 15.0
STOP = threading.Event()
"""Child: set when the server side writes a line to our stdin (its measurement is done)."""


# ---- participants (child) ------------------------------------------------------------------------
async def participant(url: str, frames: list[bytes], seconds: float, results: list) -> None:
    from websockets.asyncio.client import connect

    acks: asyncio.Queue = asyncio.Queue()
    flags = {"calibrated": asyncio.Event(), "episode_end": asyncio.Event(), "stage": None}
    rtts = []
    async with connect(url, max_size=None) as ws:

        async def reader():
            async for raw in ws:
                msg = json.loads(raw)
                t = msg["type"]
                if t == "frame_ack":
                    acks.put_nowait(msg)
                elif t == "calibration_done":
                    flags["calibrated"].set()
                elif t == "episode_end":
                    flags["episode_end"].set()
                elif t == "progress":
                    flags["stage"] = msg["stage"]

        rtask = asyncio.create_task(reader())
        k = 0

        async def send_frame():
            nonlocal k
            t0 = time.perf_counter()
            await ws.send(frames[k % len(frames)])
            k += 1
            await acks.get()
            rtts.append((time.perf_counter() - t0) * 1000)
            await asyncio.sleep(max(0.0, 1 / FPS - (time.perf_counter() - t0)))

        await ws.send(json.dumps({"type": "calibrate"}))
        while not flags["calibrated"].is_set():
            await send_frame()
        end = time.perf_counter() + seconds
        while time.perf_counter() < end and not STOP.is_set():
            flags["episode_end"].clear()
            await ws.send(json.dumps({"type": "start"}))
            while (
                not flags["episode_end"].is_set()
                and time.perf_counter() < end
                and not STOP.is_set()
            ):
                await send_frame()
        rtask.cancel()
    results.append(
        {
            "frames": k,
            "client_rtt_p50_ms": float(np.percentile(rtts, 50)),
            "client_rtt_p95_ms": float(np.percentile(rtts, 95)),
        }
    )


def run_participants(urls: list[str], seconds: float) -> None:
    from gaze import testing

    gazes = [(-1, 0), (1, 0), (0, -1), (0, 1), (0.5, 0.3)]
    results: list = []
    threading.Thread(target=lambda: (sys.stdin.readline(), STOP.set()), daemon=True).start()

    async def main():
        tasks = []
        for i, url in enumerate(urls):
            frames = [
                testing.jpeg(
                    dx=8 * np.sin(j),
                    dy=-6,
                    gaze=gazes[(i + j // 6) % len(gazes)],
                    noise=2.0,
                    seed=100 * i + j,
                )
                for j in range(30)
            ]
            tasks.append(participant(url, frames, seconds, results))
        await asyncio.gather(*tasks)

    asyncio.run(main())
    print(json.dumps(results))


# ---- server (this process) -----------------------------------------------------------------------
def gaze_workers_cpu_s(app) -> float:
    """CPU seconds of the server's gaze worker processes so far (0 without
    settings.frame_processes): they do the frames' work, so the server's cost includes them."""
    procs = app.state.ctx.pipelines.processes
    if procs is None:
        return 0.0
    return procs.cpu_s()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs, q):
    return None if len(xs) == 0 else round(float(np.percentile(np.asarray(xs, float), q)), 3)


class LoopLag:
    """Probe on the server's event loop: how late does a 10 ms sleep wake up?"""

    def __init__(self):
        self.lags: list[float] = []
        self.task = None

    async def run(self):
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(0.010)
            self.lags.append((time.perf_counter() - t0 - 0.010) * 1000)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0, help="length of one measurement window")
    ap.add_argument(
        "--frame-processes",
        type=int,
        default=0,
        help="settings.frame_processes: gaze worker processes (0: the server's frame threads)",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=4,
        help="windows per kind; with the most participants, no-fine-tuning and fine-tuning "
        "windows alternate",
    )
    ap.add_argument("--participants", type=int, nargs="+", default=[1, 8])
    ap.add_argument(
        "--finetune-in-thread",
        action="store_true",
        help="fine-tune in a thread of the server process (the slower alternative, for comparison)",
    )
    ap.add_argument(
        "--client-nice",
        type=int,
        default=10,
        help="nice value of the simulated participants' process: they stand in for browsers on "
        "other machines, so they should not take CPU from the server being measured",
    )
    ap.add_argument(
        "--finetune-priority", default="idle", help='"idle" (SCHED_IDLE) or a nice value'
    )
    ap.add_argument(
        "--finetune-at",
        choices=("max", "all"),
        default="max",
        help="alternate fine-tuning windows at the largest participant count only, or at all",
    )
    ap.add_argument("--budget-ms", type=float, default=25.0, help="p95 budget for `capacity`")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of p95 against participants")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "server" / "bench.json")
    a = ap.parse_args()
    if a.participants == ["child"]:
        return

    import httpx
    import uvicorn

    from interface.dataset import TrajectoryDataset
    from interface.directional import DirectionalInterface
    from interface.orbit.config import make_config
    from interface.orbit.pretrain import pretrain
    from interface.rollout import rollout
    from interface.threads import limit_threads
    from interface.users.command_model import CommandModelConfig
    from interface.users.simulated import SimulatedUser
    from server.app import create_app, uvicorn_options
    from server.live.finetune import OfflineSource
    from server.live.gaze_processes import process_cpu_s
    from server.settings import Settings

    limit_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="orbit-bench-"))
    port = free_port()
    settings = Settings(
        db_url=f"sqlite:///{tmp / 'bench.db'}",
        token=TOKEN,
        runs_dir=tmp / "runs",
        port=port,
        finetune_process=not a.finetune_in_thread,
        finetune_priority=a.finetune_priority,
        frame_processes=a.frame_processes,
    )
    app = create_app(settings)
    server = uvicorn.Server(
        uvicorn.Config(
            app, host="127.0.0.1", port=port, log_level="warning", **uvicorn_options(settings)
        )
    )
    loop_holder: dict = {}

    def serve():
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        loop_holder["loop"] = loop
        loop.run_until_complete(server.serve())

    threading.Thread(target=serve, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    loop = loop_holder["loop"]
    lag = LoopLag()
    asyncio.run_coroutine_threadsafe(lag.run(), loop)
    api = httpx.Client(  # a long timeout: on a loaded machine creating a study took > 5 s
        base_url=f"http://127.0.0.1:{port}",
        headers={"Authorization": f"Bearer {TOKEN}"},
        timeout=60.0,
    )
    proto = {
        "name": "bench",
        "seed": 1,
        "calibration": {"frames_per_target": 10, "settle_s": 0.0},
        "phases": [{"id": "A", "interface": "directional", "episodes": 100000, "survey": False}],
    }

    # A small pretrained agent and its offline data for the fine-tuning scenario (Alg. 1 updates).
    rng = np.random.default_rng(0)
    user = SimulatedUser("nav", CommandModelConfig(projection_seed=2))
    episodes = rollout("nav", DirectionalInterface.calibrate("nav", user, rng), user, 64, rng)
    offline = TrajectoryDataset.from_episodes(episodes)
    agent = pretrain(offline, make_config("nav", "orbit", "tiny"), seed=0, progress=False)

    # Cost of one ORBIT act (the heavier interface; ticks run inline on the event loop).
    iface = agent.as_interface()
    iface.reset(1)
    feats = np.abs(np.random.default_rng(1).normal(size=(1, 128))).astype(np.float32)
    act_ms = []
    for _ in range(300):
        t0 = time.perf_counter()
        iface.act(np.zeros((1, 2), np.float32), feats)
        act_ms.append((time.perf_counter() - t0) * 1000)

    agent.save(tmp / "base.pt")
    worker = app.state.ctx.finetune_worker  # the server's own fine-tuning worker
    worker.init(
        "bench",
        {
            "base_checkpoint": str(tmp / "base.pt"),
            "participant_checkpoint": str(tmp / "ft.pt"),
            "offline": OfflineSource(dataset=offline),
            "online_history": [],
        },
    )

    def scenario(n: int, rounds: int, with_finetune: bool) -> list[dict]:
        """n participants stream for the whole run; the measurement windows alternate between
        no fine-tuning and fine-tuning running back to back (when with_finetune), so both see
        the same (shared, varying) machine load."""
        sid = api.post(
            "/api/studies", json={"name": f"bench-{n}-{time.time()}", "protocol": proto}
        ).json()["id"]
        links = [
            api.post(f"/api/studies/{sid}/participants", json={"code": f"B{i}"}).json()
            for i in range(n)
        ]
        urls = [f"ws://127.0.0.1:{port}/ws/participant/{p['secret']}" for p in links]
        warm = 8.0  # child start-up, calibration and first episodes before the first window
        kinds = [False, True] * rounds if with_finetune else [False] * rounds
        total = warm + len(kinds) * (a.seconds + 1.5) + 2
        nice = (
            ["/usr/bin/nice", "-n", str(a.client_nice)]
            if a.client_nice and Path("/usr/bin/nice").exists()
            else []
        )
        t_child = time.time()
        child = subprocess.Popen(
            [*nice, sys.executable, __file__, "--child", json.dumps(urls), str(total + 240)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        time.sleep(warm)
        # on a loaded machine the (niced) clients may take longer than `warm` to connect and
        # calibrate: wait until every participant is in an episode (the child's run is timed
        # from its own start, so it is given that extra time too)
        deadline = time.time() + 240
        while True:
            sessions = [app.state.registry.get(p["participant_id"]) for p in links]
            if all(s is not None and s.episode is not None for s in sessions):
                break
            if time.time() > deadline:  # the machine cannot even start them: a count not held
                child.communicate("stop\n", timeout=300)
                print(json.dumps({"participants": n, "not_started_in_s": 240}), flush=True)
                return []
            time.sleep(0.25)
        waited = time.time() - t_child
        pooled = {
            k: {
                "frame": [],
                "tick": [],
                "r2a": [],
                "age": [],
                "lag": [],
                "received": 0,
                "updates": [],
            }
            for k in (False, True)
        }
        for ft_on in kinds:
            stop = threading.Event()
            updates = pooled[ft_on]["updates"]
            if ft_on:

                def finetune_loop(stop=stop, updates=updates):
                    i = 0
                    while not stop.is_set():
                        t0 = time.perf_counter()
                        res = worker.update("bench", episodes[i % len(episodes)])
                        assert res["ok"], res["error"]
                        updates.append(time.perf_counter() - t0)
                        i += 1

                ft_thread = threading.Thread(target=finetune_loop, daemon=True)
                ft_thread.start()
            time.sleep(0.5)  # the update is running before the window opens
            for s in sessions:
                s.intake.stats.process_ms.clear()
                s.tick_ms.clear()
                s.action_ms.clear()
            lag.lags.clear()
            received0 = sum(s.intake.stats.received for s in sessions)
            # CPU of every thread of this (the server's) process, and of its gaze workers
            cpu0 = time.process_time() + gaze_workers_cpu_s(app)
            client_cpu0 = process_cpu_s(child.pid)  # the simulated participants (same machine)
            t_end = time.time() + a.seconds
            while time.time() < t_end:  # how old are the newest features when a tick could use them
                for s in sessions:
                    if s.episode is not None and s.intake.latest is not None:
                        pooled[ft_on]["age"].append(s.intake.age() * 1000)
                time.sleep(0.05)
            P = pooled[ft_on]
            P["frame"] += [x for s in sessions for x in list(s.intake.stats.process_ms)]
            P["tick"] += [x for s in sessions for x in list(s.tick_ms)]
            P["r2a"] += [x for s in sessions for x in list(s.action_ms)]
            P["lag"] += list(lag.lags)
            P["received"] += sum(s.intake.stats.received for s in sessions) - received0
            cpu1 = time.process_time() + gaze_workers_cpu_s(app)
            P["cpu_s"] = P.get("cpu_s", 0.0) + cpu1 - cpu0
            P["client_cpu_s"] = P.get("client_cpu_s", 0.0) + process_cpu_s(child.pid) - client_cpu0
            stop.set()
            if ft_on:
                ft_thread.join(60)
            time.sleep(1.0)
        out, _ = child.communicate("stop\n", timeout=300)  # the windows are done: stop
        clients = json.loads(out.strip().splitlines()[-1])
        drops = sum(s.intake.stats.dropped for s in sessions)
        results = []
        for ft_on in sorted({*kinds}):
            P = pooled[ft_on]
            window = a.seconds * kinds.count(ft_on)
            res = {
                "participants": n,
                "finetune_running": ft_on,
                "measured_s": window,
                "frames": len(P["frame"]),
                "frames_per_s_per_participant": round(P["received"] / window / n, 2),
                # load-independent cost: server CPU per received frame (frames, ticks, the
                # event loop and the store), and how many cores it kept busy
                "server_cpu_ms_per_frame": round(1000 * P["cpu_s"] / max(P["received"], 1), 3),
                "server_cores_busy": round(P["cpu_s"] / window, 3),
                "client_cores_busy": round(P["client_cpu_s"] / window, 3),
                "frame_ms_p50": pct(P["frame"], 50),
                "frame_ms_p95": pct(P["frame"], 95),
                "tick_ms_p50": pct(P["tick"], 50),
                "tick_ms_p95": pct(P["tick"], 95),
                "ticks": len(P["tick"]),
                "receive_to_action_ms_p50": pct(P["r2a"], 50),
                "receive_to_action_ms_p95": pct(P["r2a"], 95),
                "features_age_at_tick_ms_p50": pct(P["age"], 50),
                "loop_lag_ms_p50": pct(P["lag"], 50),
                "loop_lag_ms_p95": pct(P["lag"], 95),
                "dropped_frames_whole_run": drops,
                "clients_start_s": round(waited, 1),
                "client_rtt_ms_p95_mean_whole_run": round(
                    float(np.mean([c["client_rtt_p95_ms"] for c in clients])), 2
                ),
            }
            if ft_on:
                res["finetune_updates"] = len(P["updates"])
                res["finetune_update_s_p50"] = pct(P["updates"], 50)
            print(json.dumps(res), flush=True)
            results.append(res)
        return results

    results = []
    not_started = []
    for n in a.participants:
        ft_here = a.finetune_at == "all" or n == max(a.participants)
        rows = scenario(n, a.rounds, with_finetune=ft_here)
        print(f"load average {os.getloadavg()}", flush=True)
        if not rows:  # more participants will not start either
            not_started = [m for m in a.participants if m >= n]
            break
        results += rows
        partial = a.out.with_suffix(".partial.json")
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.write_text(json.dumps(results, indent=2) + "\n")  # kept if a later count fails
    # the targets compare the largest count that has both kinds of window (with --finetune-at
    # max and that count not started, no fine-tuning row exists: compare the base with itself)
    with_ft = [r["participants"] for r in results if r["finetune_running"]]
    most = max(with_ft or [r["participants"] for r in results])
    base = next(r for r in results if r["participants"] == most and not r["finetune_running"])
    ft = next((r for r in results if r["finetune_running"] and r["participants"] == most), base)
    summary = {
        "command": "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py "
        + " ".join(sys.argv[1:]),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "loadavg_at_end": os.getloadavg(),
            "note": "2 cores shared with other engineers' jobs",
        },
        "settings": {
            "control_hz": settings.control_hz,
            "frame_workers": app.state.ctx.frame_threads,  # the frame threads actually used
            "frame_processes": settings.frame_processes,
            "finetune_process": settings.finetune_process,
            "finetune_priority": settings.finetune_priority,
            "inline_ticks": settings.inline_ticks,
            "client_process_nice": a.client_nice,
            "featurizer": settings.featurizer,
            "frame": "640x480 JPEG q85",
            "client_fps_cap": FPS,
        },
        "orbit_act_ms": {"p50": pct(act_ms, 50), "p95": pct(act_ms, 95)},
        "scenarios": results,
        "targets": {
            "p95_receive_to_action_ms_8_participants": base["receive_to_action_ms_p95"],
            "p95_under_25ms": bool(
                base["receive_to_action_ms_p95"] is not None
                and base["receive_to_action_ms_p95"] < 25
            ),
            "finetune_p95_increase_pct": round(
                100 * (ft["receive_to_action_ms_p95"] / base["receive_to_action_ms_p95"] - 1), 1
            ),
            "finetune_adds_under_20pct": bool(
                ft["receive_to_action_ms_p95"] < 1.2 * base["receive_to_action_ms_p95"]
            ),
        },
    }
    summary["capacity"] = capacity(results, a.budget_ms)
    summary["capacity"]["counts_not_started_within_240_s"] = not_started
    summary["capacity"]["cpu_bound_participants_by_count_measured_at"] = cpu_bound_participants(
        results, os.cpu_count() or 1
    )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(summary, indent=2) + "\n")
    a.out.with_suffix(".partial.json").unlink(missing_ok=True)
    print(json.dumps(summary["targets"], indent=2))
    print(json.dumps(summary["capacity"], indent=2))
    if a.plot:
        plot_capacity(summary, a.budget_ms, a.plot)
    server.should_exit = True


def cpu_bound_participants(results: list[dict], cores: int, fps: float = FPS) -> dict:
    """What the CPU alone allows: cores / (server CPU per frame x fps), from the measured cost
    per frame at each count (an upper bound: it assumes the cores are the server's alone and
    ignores queueing, which is what makes a p95 grow before the cores are full)."""
    out = {}
    for r in results:
        if r["finetune_running"] or not r["server_cpu_ms_per_frame"]:
            continue
        out[r["participants"]] = round(cores / (r["server_cpu_ms_per_frame"] / 1000 * fps), 1)
    return out


def capacity(results: list[dict], budget_ms: float) -> dict:
    """The most participants held under budget_ms at p95, with and without fine-tuning: every
    count up to it must be under budget too (a curve that dips back under is not capacity)."""
    out: dict = {"budget_ms": budget_ms}
    for ft_on in (False, True):
        rows = sorted(
            (r for r in results if r["finetune_running"] is ft_on), key=lambda r: r["participants"]
        )
        if not rows:
            continue
        key = "with_finetune" if ft_on else "without_finetune"
        for metric in ("receive_to_action_ms_p95", "frame_ms_p95", "tick_ms_p95"):
            held = 0
            for r in rows:
                if r[metric] is None or r[metric] >= budget_ms:
                    break
                held = r["participants"]
            out.setdefault(key, {})[f"participants_under_budget_by_{metric}"] = held
        out[key]["counts_measured"] = [r["participants"] for r in rows]
    return out


def plot_capacity(summary: dict, budget_ms: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    styles = {False: "-", True: "--"}
    for ft_on in (False, True):
        rows = sorted(
            (r for r in summary["scenarios"] if r["finetune_running"] is ft_on),
            key=lambda r: r["participants"],
        )
        if not rows:
            continue
        n = [r["participants"] for r in rows]
        tag = "fine-tuning running" if ft_on else "no fine-tuning"
        for metric, colour in (
            ("receive_to_action_ms_p95", "C0"),
            ("frame_ms_p95", "C1"),
            ("tick_ms_p95", "C2"),
        ):
            label = f"{metric.replace('_ms_p95', '').replace('_', ' ')} p95, {tag}"
            ax.plot(
                n, [r[metric] for r in rows], styles[ft_on], color=colour, marker="o", label=label
            )
    ax.axhline(budget_ms, color="k", lw=0.8, ls=":", label=f"{budget_ms:g} ms budget")
    load = summary["machine"]["loadavg_at_end"]
    ax.set_xlabel(f"participants streaming at {FPS:g} fps")
    ax.set_ylabel("server time, ms (p95)")
    ax.set_yscale("log")
    ax.set_title(
        f"One {summary['machine']['cpus']}-core server, shared machine (load {load[0]:.1f} at end)",
        fontsize=9,
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "--child":
        run_participants(json.loads(sys.argv[2]), float(sys.argv[3]))
    else:
        main()
