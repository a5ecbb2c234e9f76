"""`orbit gaze features` on an image and a video, `orbit gaze bench` (tiny run)."""

from __future__ import annotations

import json

import cv2
import numpy as np
from typer.testing import CliRunner

from gaze import testing
from server.cli import app

runner = CliRunner()


def test_features_of_a_jpeg_file(tmp_path):
    path = tmp_path / "frame.jpg"
    path.write_bytes(testing.jpeg(dx=40, noise=2.0))
    r = runner.invoke(app, ["gaze", "features", str(path), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["status"] == "ok" and len(out["features"]) == 128 and out["eyes_detected"] == 2
    human = runner.invoke(app, ["gaze", "features", str(path)])
    assert human.exit_code == 0 and "ok face" in human.output


def test_features_of_a_video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 480))
    assert writer.isOpened()
    for i in range(8):
        writer.write(testing.face_frame(dx=4 * i, gaze=(np.sin(i), 0), noise=2.0, seed=i))
    writer.write(testing.blank_frame())
    writer.release()
    r = runner.invoke(app, ["gaze", "features", str(path), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert [o["status"] for o in out] == ["ok"] * 8 + ["no_face"]
    assert out[0]["event"] == "acquired" and out[1]["event"] == "tracked"  # one pipeline, tracked
    r = runner.invoke(app, ["gaze", "features", str(path), "--json", "--max-frames", "3"])
    assert len(json.loads(r.output)) == 3


def test_features_bad_files(tmp_path):
    r = runner.invoke(app, ["gaze", "features", str(tmp_path / "missing.jpg")])
    assert r.exit_code == 2 and "no such file" in r.output
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8 definitely not a whole jpeg")
    r = runner.invoke(app, ["gaze", "features", str(bad), "--json"])
    assert r.exit_code == 1 and json.loads(r.output)["status"] == "invalid_frame"
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 100)
    r = runner.invoke(app, ["gaze", "features", str(junk)])
    assert r.exit_code == 2 and "neither an image nor a video" in r.output
    r = runner.invoke(
        app,
        [
            "gaze",
            "features",
            str(bad),
            "--featurizer",
            "itracker",
            "--checkpoint",
            str(tmp_path / "none.pth.tar"),
        ],
    )
    assert r.exit_code == 2 and "not shipped" in r.output


def test_bench_json(tmp_path):
    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["gaze", "bench", "--frames", "12", "--json", "--out", str(out)])
    assert r.exit_code == 0, r.output
    result = json.loads(r.output)
    assert json.loads(out.read_text())["pipeline_ms"] == result["pipeline_ms"]
    assert result["statuses"] == {"ok": 12}
    assert result["threads"]["opencv"] == 1
    assert result["pipeline_ms"]["p50"] > 0 and result["decode_only_ms"]["p50"] > 0
