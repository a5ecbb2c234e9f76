"""Subcommands of `orbit` (see server/cli/__init__.py): the webcam gaze pipeline.

    orbit gaze bench [--frames 300] [--featurizer appearance] [--json]
        [--out results/gaze/bench.json]
    orbit gaze features IMAGE_OR_VIDEO [--json] [--featurizer appearance|itracker --checkpoint PATH]

The pipeline itself lives in gaze/; these commands parse arguments and print results.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

gaze_app = typer.Typer(
    name="gaze",
    help="Webcam gaze features (128-D x_t): latency benchmark, features of a file.",
    no_args_is_help=True,
    add_completion=False,
)

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


@gaze_app.command("bench")
def bench(
    frames: int = typer.Option(300, help="Timed frames (640x480 JPEG webcam sequence)."),
    featurizer: str = typer.Option("appearance", help="appearance | itracker"),
    checkpoint: str | None = typer.Option(None, help="iTracker checkpoint (itracker only)."),
    random_itracker: bool = typer.Option(
        False, help="itracker with seeded random weights (timing only)."
    ),
    seed: int = typer.Option(0, help="Seed of the synthetic session."),
    out: Path | None = typer.Option(None, help="Also write the figures to this JSON file."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
) -> None:
    """Per-frame latency (decode + detect/track + featurize) on one core vs. cv2.imdecode alone."""
    from gaze.benchmark import BenchConfig, run_benchmark

    result = run_benchmark(
        BenchConfig(
            frames=frames,
            featurizer=featurizer,
            checkpoint=checkpoint,
            random_itracker=random_itracker,
            seed=seed,
        )
    )
    result["command"] = (
        "orbit gaze " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "orbit gaze bench"
    )
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    p, d = result["pipeline_ms"], result["decode_only_ms"]
    typer.echo(f"featurizer {featurizer}, {frames} frames 640x480, 1 thread")
    typer.echo(f"pipeline     p50 {p['p50']:.3f} ms  p95 {p['p95']:.3f} ms  p99 {p['p99']:.3f} ms")
    typer.echo(f"imdecode     p50 {d['p50']:.3f} ms  p95 {d['p95']:.3f} ms")
    typer.echo(
        f"ratio        p50 {result['ratio_to_decode']['p50']:.2f}x  p95 "
        f"{result['ratio_to_decode']['p95']:.2f}x"
    )
    for stage, v in result["pipeline_stage_ms"].items():
        typer.echo(f"  {stage:<10} p50 {v['p50']:.3f} ms  p95 {v['p95']:.3f} ms")
    typer.echo(
        f"acquire (fresh pipeline) p50 {result['acquire_ms']['p50']:.2f} ms; "
        f"no-face frame p50 {result['no_face_ms']['p50']:.2f} ms"
    )
    typer.echo(f"targets {result['targets']}")


def _is_image(path: Path) -> bool:
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return True
    head = path.read_bytes()[:8]
    return head[:2] == b"\xff\xd8" or head == b"\x89PNG\r\n\x1a\n"


@gaze_app.command("features")
def features(
    path: Path = typer.Argument(
        ..., help="A JPEG/PNG image or a video file (one pipeline over all frames)."
    ),
    featurizer: str = typer.Option("appearance", help="appearance | itracker"),
    checkpoint: str | None = typer.Option(None, help="iTracker checkpoint (itracker only)."),
    max_frames: int = typer.Option(0, help="Video: stop after this many frames (0 = all)."),
    as_json: bool = typer.Option(
        False, "--json", help="Print results as JSON (one object, or a list for a video)."
    ),
) -> None:
    """The 128-D features of an image, or of each frame of a video."""
    from gaze import GazePipeline

    if not path.is_file():
        typer.echo(f"error: no such file: {path}", err=True)
        raise typer.Exit(2)
    kw = {"checkpoint": checkpoint} if featurizer == "itracker" else {}
    try:
        pipe = GazePipeline(featurizer=featurizer, **kw)
    except (ValueError, FileNotFoundError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc

    if _is_image(path):
        result = pipe.process(path.read_bytes())
        if as_json:
            typer.echo(json.dumps(result.to_dict()))
        else:
            _print_result(str(path), result)
        raise typer.Exit(0 if result.status != "invalid_frame" else 1)

    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        typer.echo(f"error: {path} is neither an image nor a video OpenCV can read", err=True)
        raise typer.Exit(2)
    results = []
    try:
        while not max_frames or len(results) < max_frames:
            ok, frame = cap.read()
            if not ok:
                break
            r = pipe.process(frame)
            results.append(r)
            if not as_json:
                _print_result(f"frame {len(results) - 1}", r)
    finally:
        cap.release()
    if not results:
        typer.echo(f"error: no frames could be read from {path}", err=True)
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps([dict(r.to_dict(), frame=i) for i, r in enumerate(results)]))


def _print_result(label: str, r) -> None:
    if r.ok:
        x, y, w, h = r.face_box
        f = r.features
        typer.echo(
            f"{label}: ok face ({x:.0f},{y:.0f},{w:.0f}x{h:.0f}) eyes {r.eyes_detected} "
            f"[{r.event}] {r.timings['total']:.2f} ms; x[:4]={[round(float(v), 3) for v in f[:4]]} "
            f"|x|={float((f**2).sum() ** 0.5):.3f}"
        )
    else:
        typer.echo(f"{label}: {r.status} ({r.reason})")


def register(app: typer.Typer) -> None:
    """Add this module's subcommands to the root app."""
    app.add_typer(gaze_app, name="gaze")
