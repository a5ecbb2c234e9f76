"""Gaze pipeline latency on one core (and how much gaze its features carry).

    .venv/bin/python benchmarks/bench_gaze.py [--frames 300] [--no-signal] [--itracker-random]

Writes results/gaze/bench.json: JPEG decode + detect/track + featurize of 640x480 webcam-like
frames, p50/p95 per frame with cv2.setNumThreads(1) and torch 1 thread, next to cv2.imdecode
alone on the same frames (the floor). Targets: p95 < 10 ms and at most 4x the decode time.
With the signal probe (default) also results/gaze/signal.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gaze.benchmark import BenchConfig, run_benchmark  # noqa: E402


def signal_probe(frames: int = 400, seed: int = 0) -> dict:
    """How much gaze the appearance features carry: a participant holding still (head jitter
    2 px, 1% size; sensor noise 3; JPEG 85) looks at random points; only the irises move. A
    ridge map (the directional interface's GazeEstimator) fitted on the first half of the
    frames is evaluated on the second half: R^2 of the 2-D gaze, and 4-direction accuracy.
    Here, not in gaze/, because it measures through the directional interface's estimator and
    gaze/ imports nothing from interface/."""
    import cv2
    import numpy as np

    from gaze import GazePipeline, testing
    from gaze.featurizers import EYE_TERMS, HEAD_TERMS
    from interface.directional import GazeEstimator

    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    pipe = GazePipeline()
    feats, gazes = [], []
    for i in range(frames):
        gaze = rng.uniform(-1, 1, 2)
        r = pipe.process(
            testing.jpeg(
                dx=rng.normal(0, 2),
                dy=rng.normal(0, 2),
                scale=1 + rng.normal(0, 0.01),
                gaze=tuple(gaze),
                noise=3.0,
                seed=seed * 100_003 + i,
            )
        )
        if r.ok:
            feats.append(r.features)
            gazes.append(gaze)
    x, g = np.asarray(feats), np.asarray(gazes)
    n = len(x) // 2
    out = {
        "frames": frames,
        "frames_with_face": len(x),
        "train": n,
        "test": len(x) - n,
        "seed": seed,
    }
    for name, cols in (
        ("all_128", slice(0, 128)),
        ("eye_terms_0_103", EYE_TERMS),
        ("head_terms_104_127", HEAD_TERMS),
    ):
        est = GazeEstimator().fit(x[:n, cols], g[:n])
        pred = est.predict(x[n:, cols])
        r2 = 1 - ((pred - g[n:]) ** 2).sum(0) / ((g[n:] - g[n:].mean(0)) ** 2).sum(0)
        # 4 directions: the dominant axis of the true and the estimated gaze
        true_dir = np.where(
            np.abs(g[n:, 0]) > np.abs(g[n:, 1]), np.sign(g[n:, 0]) + 1, np.sign(g[n:, 1]) + 5
        )
        pred_dir = np.where(
            np.abs(pred[:, 0]) > np.abs(pred[:, 1]),
            np.sign(pred[:, 0]) + 1,
            np.sign(pred[:, 1]) + 5,
        )
        out[name] = {
            "r2_x": round(float(r2[0]), 4),
            "r2_y": round(float(r2[1]), 4),
            "direction_accuracy": round(float((true_dir == pred_dir).mean()), 4),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5, help="replays; per-frame minimum is reported")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "gaze")
    ap.add_argument("--no-signal", action="store_true", help="skip the gaze-signal probe")
    ap.add_argument(
        "--itracker-random",
        action="store_true",
        help="also time the itracker featurizer (seeded random weights)",
    )
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/bench_gaze.py " + " ".join(sys.argv[1:])

    result = run_benchmark(BenchConfig(frames=args.frames, repeats=args.repeats))
    result["command"] = command.strip()
    if args.itracker_random:
        it = run_benchmark(
            BenchConfig(
                frames=min(args.frames, 60),
                featurizer="itracker",
                random_itracker=True,
                acquire_frames=5,
                repeats=1,
            )
        )
        result["itracker_random_weights"] = {
            k: it[k]
            for k in ("pipeline_ms", "pipeline_stage_ms", "decode_only_ms", "ratio_to_decode")
        }
    (args.out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    p, d = result["pipeline_ms"], result["decode_only_ms"]
    pc, dc = result["pipeline_cpu_ms"], result["decode_only_cpu_ms"]
    print(
        f"CPU time: pipeline p50 {pc['p50']:.3f} p95 {pc['p95']:.3f} ms | imdecode p50 "
        f"{dc['p50']:.3f} "
        f"p95 {dc['p95']:.3f} ms (load {result['machine']['loadavg_1min']})"
    )
    print(
        f"pipeline p50 {p['p50']:.3f} ms p95 {p['p95']:.3f} ms | imdecode p50 {d['p50']:.3f} ms "
        f"p95 {d['p95']:.3f} ms | ratio p50 {result['ratio_to_decode']['p50']:.2f}x "
        f"p95 {result['ratio_to_decode']['p95']:.2f}x | {result['targets']}"
    )
    for stage, v in result["pipeline_stage_ms"].items():
        print(f"  {stage:<10} p50 {v['p50']:.3f} ms p95 {v['p95']:.3f} ms")
    print(
        f"  acquire p50 {result['acquire_ms']['p50']:.2f} ms, no-face p50 "
        f"{result['no_face_ms']['p50']:.2f} ms"
    )
    if "itracker_random_weights" in result:
        q = result["itracker_random_weights"]["pipeline_ms"]
        print(f"itracker (random weights) p50 {q['p50']:.2f} ms p95 {q['p95']:.2f} ms")
    if not args.no_signal:
        sig = signal_probe()
        sig["command"] = command.strip()
        (args.out / "signal.json").write_text(json.dumps(sig, indent=2) + "\n")
        print("signal probe (held-out):", {k: v for k, v in sig.items() if isinstance(v, dict)})


if __name__ == "__main__":
    main()
