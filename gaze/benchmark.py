"""Per-frame latency of the gaze pipeline on one core, against the JPEG-decode floor.

Used by ``orbit gaze bench`` and ``benchmarks/bench_gaze.py``. The frames are a realistic
640x480 webcam sequence made from the astronaut photo (:mod:`gaze.testing`): the head
drifts slowly (+-40 px, +-5% size), the gaze jumps between targets, sensor noise is added
and every frame is JPEG-encoded (quality 85) beforehand, so the timed loop is exactly
what the server does with a browser frame: ``pipeline.process(jpeg_bytes)``.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np


@dataclass
class BenchConfig:
    """What to measure."""

    frames: int = 300
    """Frames in the timed sequence (10 s of 30 fps video)."""
    warmup: int = 5
    """Frames processed before timing (the first one acquires the face)."""
    featurizer: str = "appearance"
    """Featurizer name (itracker needs ``checkpoint`` unless ``random_itracker``)."""
    checkpoint: str | None = None
    """iTracker checkpoint path."""
    random_itracker: bool = False
    """Use seeded random iTracker weights (timing only)."""
    quality: int = 85
    """JPEG quality of the frames."""
    seed: int = 0
    """Seed of head motion, gaze targets and noise."""
    acquire_frames: int = 20
    """Frames timed with a fresh pipeline each (full detection, no tracking)."""
    repeats: int = 3
    """Replays of the sequence (fresh pipeline each); per-frame minimum is reported."""


def make_sequence(n: int, seed: int = 0, quality: int = 85) -> list[bytes]:
    """n JPEG frames of a webcam session: slow head drift, gaze jumps every ~10 frames."""
    from gaze import testing

    rng = np.random.default_rng(seed)
    frames = []
    gaze = (0.0, 0.0)
    for i in range(n):
        if i % 10 == 0:
            gaze = tuple(rng.uniform(-1, 1, 2))
        frames.append(
            testing.jpeg(
                quality=quality,
                dx=40 * np.sin(i / 30) + rng.normal(0, 0.5),
                dy=15 * np.sin(i / 47) + rng.normal(0, 0.5),
                scale=1 + 0.05 * np.sin(i / 60),
                gaze=gaze,
                noise=3.0,
                seed=seed * 100_003 + i,
            )
        )
    return frames


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {
        "p50": round(float(np.percentile(a, 50)), 4),
        "p95": round(float(np.percentile(a, 95)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "mean": round(float(a.mean()), 4),
        "max": round(float(a.max()), 4),
    }


def _featurizer(cfg: BenchConfig):
    from gaze import make_featurizer

    if cfg.featurizer == "itracker" and cfg.random_itracker:
        import torch

        from gaze.itracker import ITrackerFeaturizer, ITrackerModel

        torch.manual_seed(cfg.seed)
        return ITrackerFeaturizer(model=ITrackerModel())
    kw = {"checkpoint": cfg.checkpoint} if cfg.featurizer == "itracker" else {}
    return make_featurizer(cfg.featurizer, **kw)


def run_benchmark(cfg: BenchConfig | None = None) -> dict:
    """Time decode-only and the full pipeline on the same frames; one thread everywhere."""
    from gaze import GazePipeline

    cfg = cfg or BenchConfig()
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    featurizer = _featurizer(cfg)
    frames = make_sequence(cfg.frames + cfg.warmup, cfg.seed, cfg.quality)
    bufs = [np.frombuffer(f, dtype=np.uint8) for f in frames]

    # The sequence is replayed `repeats` times, each with a fresh pipeline (same frames, same
    # tracker decisions). Decode-only and the pipeline alternate frame by frame, so both see
    # the same load (the machine may be shared). Wall time is the latency, thread CPU time
    # what is ours; the per-frame minimum over repeats filters out other processes' bursts.
    n = cfg.frames
    decode_ms, decode_cpu = np.zeros((cfg.repeats, n)), np.zeros((cfg.repeats, n))
    total_ms, total_cpu = np.zeros((cfg.repeats, n)), np.zeros((cfg.repeats, n))
    stages, events, statuses = {"decode": [], "detect": [], "featurize": []}, {}, {}
    for rep in range(cfg.repeats):
        pipe = GazePipeline(featurizer=featurizer)
        for f in frames[: cfg.warmup]:
            pipe.process(f)
        for i, (f, b) in enumerate(zip(frames[cfg.warmup :], bufs[cfg.warmup :], strict=True)):
            c0, t0 = time.thread_time(), time.perf_counter()
            img = cv2.imdecode(b, cv2.IMREAD_COLOR)
            t1, c1 = time.perf_counter(), time.thread_time()
            assert img is not None
            r = pipe.process(f)
            t2, c2 = time.perf_counter(), time.thread_time()
            decode_ms[rep, i], decode_cpu[rep, i] = (t1 - t0) * 1e3, (c1 - c0) * 1e3
            total_ms[rep, i], total_cpu[rep, i] = (t2 - t1) * 1e3, (c2 - c1) * 1e3
            if rep == 0:
                statuses[r.status] = statuses.get(r.status, 0) + 1
                if r.ok:
                    events[r.event] = events.get(r.event, 0) + 1
                    for k in stages:
                        stages[k].append(r.timings[k])
    decode_all = decode_ms.min(axis=0)

    acquire_ms = []
    for f in frames[: cfg.acquire_frames]:
        fresh = GazePipeline(featurizer=featurizer)
        t0 = time.perf_counter()
        fresh.process(f)
        acquire_ms.append((time.perf_counter() - t0) * 1e3)
    # A frame without a face costs a full-frame search every time: time it on a real scene.
    no_face = _no_face_jpeg(cfg.quality)
    no_face_ms = []
    for _ in range(cfg.acquire_frames):
        t0 = time.perf_counter()
        r = pipe.process(no_face)
        no_face_ms.append((time.perf_counter() - t0) * 1e3)
        assert r.status == "no_face", r.status

    pipeline = _pct(total_ms.min(axis=0))
    floor = _pct(decode_all)
    result = {
        "config": asdict(cfg),
        "frame": {
            "width": 640,
            "height": 480,
            "mean_jpeg_bytes": int(np.mean([len(f) for f in frames])),
        },
        "threads": {"opencv": cv2.getNumThreads(), "torch": _torch_threads()},
        "machine": {
            "cpu": _cpu_name(),
            "cores": os.cpu_count(),
            "loadavg_1min": _loadavg(),
            "python": platform.python_version(),
            "opencv": cv2.__version__,
        },
        "timing_note": (
            "*_ms: wall time per frame, minimum over the repeats (other processes' "
            "bursts filtered out); *_raw_ms: every wall sample; *_cpu_ms: thread CPU time (min "
            "over repeats); "
            "pipeline_stage_ms, acquire_ms, no_face_ms: raw wall samples. "
            "The targets are checked on *_ms."
        ),
        "decode_only_ms": floor,
        "pipeline_ms": pipeline,
        "decode_only_raw_ms": _pct(decode_ms.ravel()),
        "pipeline_raw_ms": _pct(total_ms.ravel()),
        "decode_only_cpu_ms": _pct(decode_cpu.min(axis=0)),
        "pipeline_cpu_ms": _pct(total_cpu.min(axis=0)),
        "pipeline_stage_ms": {k: _pct(v) for k, v in stages.items() if v},
        "ratio_to_decode": {
            "p50": round(pipeline["p50"] / floor["p50"], 3),
            "p95": round(pipeline["p95"] / floor["p95"], 3),
        },
        "statuses": statuses,
        "tracker_events": events,
        "acquire_ms": _pct(acquire_ms),
        "no_face_ms": _pct(no_face_ms),
        "targets": {
            "p95_under_10ms": pipeline["p95"] < 10.0,
            "p50_at_most_4x_decode": pipeline["p50"] <= 4 * floor["p50"],
            "p95_at_most_4x_decode": pipeline["p95"] <= 4 * floor["p95"],
            "p95_at_most_4x_decode_p50": pipeline["p95"] <= 4 * floor["p50"],
        },
    }
    return result


def _no_face_jpeg(quality: int) -> bytes:
    from skimage import data

    from gaze import testing

    scene = cv2.resize(
        np.ascontiguousarray(data.coffee()[:, :, ::-1]), (640, 480), interpolation=cv2.INTER_AREA
    )
    return testing.encode_jpeg(scene, quality)


def _torch_threads() -> int | None:
    try:
        import torch

        return torch.get_num_threads()
    except ImportError:  # pragma: no cover
        return None


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _loadavg() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover
        return None
