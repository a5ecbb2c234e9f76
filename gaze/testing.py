"""Realistic webcam-like test frames built from a real face photograph.

The photograph is scikit-image's ``astronaut`` (Eileen Collins, NASA, public
domain), which ships inside the package, so tests need no download. A frame is
the photo scaled and shifted onto a 640x480 canvas so that the face sits where
asked, with optional sensor noise, and (for :func:`jpeg`) re-encoded as JPEG
like a browser's webcam stream.

Gaze is simulated honestly at the pixel level: both irises of the photo are
moved inside the eyes by a smooth local warp (a flat-topped displacement bump
centred on each iris), so only the eye region changes between two frames that
differ only in ``gaze``. Everything else in the frame is bit-identical.

Used by the gaze tests and by other parts' tests (server, replay, browser) that
need real face frames::

    from gaze import testing
    bgr = testing.face_frame(dx=40, dy=-10, scale=1.1, gaze=(0.5, 0.0))
    data = testing.jpeg(dx=40, gaze=(-1, 0), quality=85)
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

FRAME_SIZE = (640, 480)
"""(width, height) of the frames made here: a typical webcam stream."""

FACE_WIDTH_PX = 160.0
"""Face width (Haar face-box width) in the frame at ``scale=1``: a person ~60 cm from a webcam."""

# Measured once on skimage.data.astronaut() (512x512): the Haar frontal-face box is
# (177, 66, 97, 97) and the iris centres (dark-pixel centroids) lie at these points.
_SRC_FACE_CENTER = (225.5, 114.5)
_SRC_FACE_WIDTH = 97.0
_SRC_IRIS_CENTERS = ((203.0, 100.0), (247.0, 102.0))
_SRC_IRIS_RADIUS = 4.0
# How far (source pixels) the irises travel at gaze = +-1. About 3/4 of an iris
# radius horizontally: the range seen when looking at the edges of a monitor.
_SRC_GAZE_RANGE = (3.0, 1.6)

BACKGROUND_BGR = (96, 104, 110)
"""Colour of the 'wall' where the shifted photo does not cover the canvas."""


_BANK_SIGMA = 32.0


@lru_cache(maxsize=1)
def _noise_bank() -> np.ndarray:
    """(1024, 1280, 3) uint8 of 128 + 32 * N(0, 1) (clipped at 4 sigma), fixed seed."""
    rng = np.random.default_rng(20160627)  # CVPR 2016, iTracker's year
    normal = rng.standard_normal((1024, 1280, 3), dtype=np.float32)
    bank = np.clip(128.0 + _BANK_SIGMA * normal, 0, 255).astype(np.uint8)
    bank.setflags(write=False)
    return bank


@lru_cache(maxsize=1)
def _astronaut_bgr() -> np.ndarray:
    try:
        from skimage import data  # scikit-image ships the photo; imported lazily (dev extra)
    except ImportError as exc:  # pragma: no cover - dev extra installed in tests
        raise ImportError(
            "gaze.testing needs scikit-image for its face photo: pip install 'orbit-hmi[dev]'"
        ) from exc

    rgb = data.astronaut()
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    bgr.setflags(write=False)
    return bgr


def _move_irises(src: np.ndarray, gaze: tuple[float, float]) -> np.ndarray:
    """Return a copy of the photo with both irises displaced by ``gaze`` (x right, y down).

    Backward warp: output pixel p samples the source at p - d * w(|p - c|), where
    w is 1 inside the iris and falls off as a Gaussian of width ~ an iris radius
    outside it, so the iris moves rigidly and the surrounding sclera/lids stretch
    smoothly (the displacement gradient stays < 1, so the warp is invertible).
    """
    gx, gy = float(gaze[0]), float(gaze[1])
    if gx == 0.0 and gy == 0.0:
        return src
    out = src.copy()
    dx, dy = gx * _SRC_GAZE_RANGE[0], gy * _SRC_GAZE_RANGE[1]
    r0, falloff = _SRC_IRIS_RADIUS, 3.5
    half = int(r0 + 4 * falloff)
    for cx, cy in _SRC_IRIS_CENTERS:
        x0, y0 = int(cx) - half, int(cy) - half
        x1, y1 = int(cx) + half + 1, int(cy) + half + 1
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        r = np.hypot(xs - cx, ys - cy)
        w = np.where(r <= r0, 1.0, np.exp(-((r - r0) ** 2) / (2 * falloff**2))).astype(np.float32)
        map_x = xs - dx * w
        map_y = ys - dy * w
        out[y0:y1, x0:x1] = cv2.remap(
            src, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
        )
    return out


def face_frame(
    dx: float = 0.0,
    dy: float = 0.0,
    scale: float = 1.0,
    gaze: tuple[float, float] = (0.0, 0.0),
    noise: float = 0.0,
    seed: int = 0,
    size: tuple[int, int] = FRAME_SIZE,
) -> np.ndarray:
    """A BGR uint8 webcam-like frame with the astronaut's face in it.

    Args:
        dx, dy: where the face centre sits, in pixels right/down of the frame centre.
        scale: face size relative to :data:`FACE_WIDTH_PX` (1.0 -> a ~160 px wide face box).
        gaze: iris displacement in [-1, 1]^2, x to the viewer's right, y down.
            (-1, 0) moves both irises to the left of the image.
        noise: standard deviation of additive Gaussian sensor noise, in grey levels.
        seed: seed of that noise (same seed, same frame).
        size: (width, height) of the frame.
    """
    width, height = size
    src = _move_irises(_astronaut_bgr(), gaze)
    k = scale * FACE_WIDTH_PX / _SRC_FACE_WIDTH
    tx = width / 2 + dx - k * _SRC_FACE_CENTER[0]
    ty = height / 2 + dy - k * _SRC_FACE_CENTER[1]
    affine = np.array([[k, 0.0, tx], [0.0, k, ty]], dtype=np.float64)
    frame = cv2.warpAffine(
        src,
        affine,
        (width, height),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=BACKGROUND_BGR,
    )
    if noise > 0:
        # Gaussian grain from a fixed bank (offset chosen by the seed): one saturating C pass,
        # ~10x cheaper than drawing 921,600 normals per frame, and deterministic.
        bank = _noise_bank()
        rng = np.random.default_rng(seed)
        oy = int(rng.integers(0, bank.shape[0] - height + 1))
        ox = int(rng.integers(0, bank.shape[1] - width + 1))
        grain = bank[oy : oy + height, ox : ox + width]
        beta = float(noise) / _BANK_SIGMA
        frame = cv2.addWeighted(frame, 1.0, grain, beta, -128.0 * beta)
    return frame


def image_gaze(
    screen_direction: tuple[float, float], magnitude: float = 0.8
) -> tuple[float, float]:
    """The ``gaze`` argument of :func:`face_frame` for a person looking toward a screen
    direction (x to the person's right, y up, the directional interface's convention), seen
    by an unmirrored webcam: their right is the image's left, and up is image y < 0."""
    return (-magnitude * float(screen_direction[0]), -magnitude * float(screen_direction[1]))


def face_box_expected(
    dx: float = 0.0, dy: float = 0.0, scale: float = 1.0, size: tuple[int, int] = FRAME_SIZE
) -> tuple[float, float, float, float]:
    """Where the Haar face box of the photo lands in a :func:`face_frame` (x, y, w, h)."""
    width, height = size
    w = scale * FACE_WIDTH_PX
    return (width / 2 + dx - w / 2, height / 2 + dy - w / 2, w, w)


def jpeg(quality: int = 85, **frame_kwargs) -> bytes:
    """:func:`face_frame` encoded as JPEG bytes, like one frame from a browser webcam."""
    return encode_jpeg(face_frame(**frame_kwargs), quality=quality)


def encode_jpeg(bgr: np.ndarray, quality: int = 85) -> bytes:
    """Encode a BGR frame as JPEG bytes (OpenCV/libjpeg, baseline)."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def blank_frame(value: int = 128, size: tuple[int, int] = FRAME_SIZE) -> np.ndarray:
    """A uniform grey BGR frame (no face)."""
    width, height = size
    return np.full((height, width, 3), value, dtype=np.uint8)


def progressive_bomb(extra_scans: int = 1000, size: tuple[int, int] = (1920, 1080)) -> bytes:
    """A valid progressive JPEG whose smallest scan is repeated `extra_scans` more times.

    libjpeg runs every scan over every block of the image, so each ~16-byte copy costs a
    full pass: 1000 copies (~35 KB) hold a decoder for about a second, 125 000 (~2 MB) for
    minutes. What gaze.frames must refuse before decoding (issue 15, item 1)."""
    import re

    w, h = size
    img = np.random.default_rng(0).integers(0, 255, (h, w), np.uint8)
    img = cv2.GaussianBlur(img, (31, 31), 10)
    ok, buf = cv2.imencode(
        ".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 50, cv2.IMWRITE_JPEG_PROGRESSIVE, 1]
    )
    assert ok
    data = buf.tobytes()
    starts = [m.start() for m in re.finditer(rb"\xff\xda", data)]
    scans = [data[a:b] for a, b in zip(starts, starts[1:] + [len(data) - 2], strict=True)]
    smallest = min(scans[1:], key=len)
    return data[: len(data) - 2] + smallest * extra_scans + b"\xff\xd9"
