"""Issue 15 item 1: hostile JPEG bytes are refused by their structure, before libjpeg decodes
anything (a progressive JPEG with repeated scans held a frame thread for minutes)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from gaze import FrameLimits, GazePipeline, InvalidFrame, decode_frame, testing


def _refusal_ms(data: bytes, limits: FrameLimits | None = None) -> tuple[float, str]:
    t0 = time.perf_counter()
    with pytest.raises(InvalidFrame) as err:
        decode_frame(data, limits=limits)
    return (time.perf_counter() - t0) * 1000.0, str(err.value)


def test_progressive_scan_bomb_refused_before_decoding():
    bomb = testing.progressive_bomb(extra_scans=1000)  # ~1 s of libjpeg work on old code
    ms, reason = _refusal_ms(bomb)
    assert "progressive" in reason
    # Structure checks only: well under the 50 ms a frame must be answered in (the bound
    # here is loose for a shared 2-core machine; benchmarks/attack.py reports the figure).
    assert min(ms, *(_refusal_ms(bomb)[0] for _ in range(4))) < 50.0
    r = GazePipeline().process(bomb)
    assert r.status == "invalid_frame" and "progressive" in r.reason


def test_plain_progressive_jpeg_is_refused():
    img = testing.face_frame()
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    _, reason = _refusal_ms(buf.tobytes())
    assert "baseline" in reason


def test_baseline_with_a_second_scan_is_refused():
    data = testing.jpeg()
    sos = data.index(b"\xff\xda")
    twice = data[:-2] + data[sos:-2] + b"\xff\xd9"  # the one scan, then a copy of it
    assert cv2.imdecode(np.frombuffer(twice, np.uint8), cv2.IMREAD_GRAYSCALE) is not None
    _, reason = _refusal_ms(twice)
    assert "more than one scan" in reason


def test_many_header_segments_are_refused():
    data = testing.jpeg()
    comments = b"".join(b"\xff\xfe\x00\x04hi" for _ in range(5000))  # 5000 COM segments
    _, reason = _refusal_ms(data[:2] + comments + data[2:])
    assert "header segments" in reason


def test_browser_like_baseline_jpeg_still_works():
    data = testing.jpeg(dx=20, dy=-10, noise=2.0)
    assert decode_frame(data).size == (640, 480)
    assert GazePipeline().process(data).status == "ok"
    # bytes some cameras append after the end-of-image marker are still fine
    assert decode_frame(data + b"\x00" * 16).size == (640, 480)


def test_jpeg_over_the_pixel_limit_is_refused_not_shrunk():
    big = np.full((2000, 3000), 120, np.uint8)
    data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 50])[1].tobytes()
    _, reason = _refusal_ms(data)
    assert "too large" in reason and "3000x2000" in reason
    # the limit is the caller's: a smaller one refuses a 640x480 frame too
    _, reason = _refusal_ms(testing.jpeg(), FrameLimits(max_pixels=320 * 240))
    assert "too large" in reason
