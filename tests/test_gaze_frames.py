"""Bad input never raises out of GazePipeline.process: it becomes a typed result with a reason."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gaze import FrameLimits, GazePipeline, InvalidFrame, decode_frame, testing


@pytest.fixture(scope="module")
def pipe() -> GazePipeline:
    cv2.setNumThreads(1)
    return GazePipeline()


@pytest.fixture(scope="module")
def face_jpeg() -> bytes:
    return testing.jpeg(dx=20, dy=-10, noise=2.0)


def _scene(name: str) -> np.ndarray:
    from skimage import data

    rgb = getattr(data, name)()
    return cv2.resize(
        np.ascontiguousarray(rgb[:, :, ::-1]), (640, 480), interpolation=cv2.INTER_AREA
    )


@pytest.mark.parametrize(
    "payload, words",
    [
        (b"", "empty"),
        (b"hello, this is not an image at all" * 10, "not a jpeg or png"),
        (b"\xff\xd8\xff\xe0" + b"\x00" * 50, "jpeg"),  # JPEG signature, garbage after it
        ("a string", "expected jpeg bytes"),
        (None, "expected jpeg bytes"),
    ],
)
def test_garbage_is_invalid_frame(pipe, payload, words):
    r = pipe.process(payload)
    assert r.status == "invalid_frame"
    assert r.features is None
    assert words in r.reason.lower()


def test_truncated_jpeg_is_invalid(pipe, face_jpeg):
    for cut in (len(face_jpeg) // 2, len(face_jpeg) - 2, 200):
        r = pipe.process(face_jpeg[:cut])
        assert r.status == "invalid_frame", cut
        assert "truncated" in r.reason or "corrupt" in r.reason
    # The complete frame still works on the same pipeline afterwards: nothing was lost.
    assert pipe.process(face_jpeg).status == "ok"


def test_corrupt_png_and_tiny_images(pipe):
    ok, png = cv2.imencode(".png", testing.blank_frame())
    assert ok
    r = pipe.process(png.tobytes()[:40])
    assert r.status == "invalid_frame"
    one_px = cv2.imencode(".jpg", np.zeros((1, 1, 3), np.uint8))[1].tobytes()
    r = pipe.process(one_px)
    assert r.status == "invalid_frame" and "too small (1x1)" in r.reason
    r = pipe.process(np.zeros((1, 1, 3), np.uint8))
    assert r.status == "invalid_frame" and "too small" in r.reason


@pytest.mark.parametrize(
    "array, words",
    [
        (np.zeros((480, 640, 3), np.float32), "uint8"),
        (np.zeros((480, 640, 2), np.uint8), "must be"),
        (np.zeros((4, 480, 640, 3), np.uint8), "must be"),
    ],
)
def test_bad_arrays(pipe, array, words):
    r = pipe.process(array)
    assert r.status == "invalid_frame" and words in r.reason


def test_huge_jpeg_is_refused_not_decoded():
    # An 8000x8000 JPEG (64 Mpx): refused by its header (a reduced decode would still read
    # every byte; issue 15 item 1), with the size in the reason.
    big = np.full((8000, 8000), 120, np.uint8)
    cv2.putText(big, "ORBIT", (500, 4000), cv2.FONT_HERSHEY_SIMPLEX, 40, 30, 60)
    data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 50])[1].tobytes()
    del big
    with pytest.raises(InvalidFrame, match="too large"):
        decode_frame(data)
    r = GazePipeline().process(data)
    assert r.status == "invalid_frame" and "8000x8000" in r.reason


def test_header_claiming_absurd_size_is_rejected_before_decoding(face_jpeg):
    # Patch the SOF height/width of a real JPEG to 60000 x 60000.
    data = bytearray(face_jpeg)
    i = 2
    while not (data[i] == 0xFF and data[i + 1] in (0xC0, 0xC2)):
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    data[i + 5 : i + 9] = (60000).to_bytes(2, "big") * 2
    with pytest.raises(InvalidFrame, match="too large"):
        decode_frame(bytes(data))
    r = GazePipeline().process(bytes(data))
    assert r.status == "invalid_frame" and "too large" in r.reason


def test_big_png_rejected_with_reason():
    limits = FrameLimits(max_pixels=100 * 100)
    ok, png = cv2.imencode(".png", np.zeros((200, 200), np.uint8))
    with pytest.raises(InvalidFrame, match="too large"):
        decode_frame(png.tobytes(), limits=limits)


def test_big_array_is_downscaled():
    frame = decode_frame(np.zeros((1800, 2400, 3), np.uint8))
    assert frame.downscale == 2 and frame.size == (1200, 900)


def test_grey_frame_and_scenes_without_faces_give_no_face(pipe):
    for img in (
        testing.blank_frame(128),
        testing.blank_frame(0),
        _scene("coffee"),
        _scene("rocket"),
    ):
        r = pipe.process(testing.encode_jpeg(img))
        assert r.status == "no_face", r
        assert r.features is None and r.reason
        assert r.frame_size == (640, 640 * 3 // 4)


def test_too_large_input_bytes_rejected():
    r = GazePipeline(config=None).process(b"\xff\xd8" + b"\x00" * (17 * 1024 * 1024))
    assert r.status == "invalid_frame" and "too large" in r.reason


def test_png_and_grey_arrays_work(face_jpeg):
    bgr = testing.face_frame()
    png = cv2.imencode(".png", bgr)[1].tobytes()
    assert GazePipeline().process(png).status == "ok"
    assert GazePipeline().process(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)).status == "ok"
    assert GazePipeline().process(cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)).status == "ok"


def test_jpeg_with_bytes_after_the_end_marker_is_accepted(face_jpeg):
    # Some cameras append data after EOI; that is a complete image, not a truncated one.
    assert GazePipeline().process(face_jpeg + b"\x00\x00TRAILER" * 10).status == "ok"
    # Progressive JPEGs are refused outright (tests/test_hardening_frames.py); a truncated
    # baseline one has no end-of-image marker after its scan.
    cut = face_jpeg[: int(len(face_jpeg) * 0.8)]
    r = GazePipeline().process(cut)
    assert r.status == "invalid_frame" and "truncated" in r.reason
