"""Turn untrusted input (JPEG bytes from a browser, or an array) into a grey (and colour) frame.

Every problem becomes :class:`InvalidFrame` with a reason a person can read; nothing
here allocates more than ``max_pixels`` worth of image, whatever the header claims.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


class InvalidFrame(ValueError):
    """The input is not a usable frame; ``str(exc)`` says why."""


@dataclass
class FrameLimits:
    """What the decoder accepts."""

    max_bytes: int = 16 * 1024 * 1024
    """Largest encoded input accepted (a 640x480 webcam JPEG is ~30-80 KB)."""
    max_pixels: int = 1920 * 1080
    """Largest frame kept after decoding. Bigger JPEGs are decoded at 1/2, 1/4 or 1/8 scale
    (libjpeg's DCT scaling, so the full image is never held); other formats above this are
    rejected."""
    max_header_pixels: int = 8192 * 8192
    """Largest image a header may declare at all; beyond this even a 1/8 decode is refused."""
    min_side: int = 48
    """Smallest width/height accepted: below this no face can be found."""


@dataclass
class Frame:
    gray: np.ndarray
    """(H, W) uint8."""
    bgr: np.ndarray | None
    """(H, W, 3) uint8, or None when colour was not asked for."""
    downscale: int = 1
    """1, 2, 4 or 8: how much a too-large input was reduced at decode."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.gray.shape[1]), int(self.gray.shape[0])


_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF header, without decoding; None if not found."""
    n = len(data)
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        seg_len = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                return None
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        if seg_len < 2:
            return None
        i += 2 + seg_len
    return None


def png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return None


def _check_size(width: int, height: int, limits: FrameLimits) -> None:
    if width < limits.min_side or height < limits.min_side:
        raise InvalidFrame(
            f"image too small ({width}x{height}); need at least {limits.min_side} px a side"
        )


def decode_frame(
    data: bytes | bytearray | memoryview | np.ndarray,
    want_color: bool = False,
    limits: FrameLimits | None = None,
) -> Frame:
    """Decode JPEG/PNG bytes (or take a BGR/grey uint8 array) into a :class:`Frame`.

    Raises :class:`InvalidFrame` for empty, non-image, truncated, tiny or oversized input.
    """
    limits = limits or FrameLimits()
    if isinstance(data, np.ndarray):
        return _from_array(data, want_color, limits)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidFrame(f"expected JPEG bytes or a uint8 image array, got {type(data).__name__}")
    data = bytes(data)
    if len(data) == 0:
        raise InvalidFrame("empty input (0 bytes)")
    if len(data) > limits.max_bytes:
        raise InvalidFrame(f"input too large ({len(data)} bytes > {limits.max_bytes})")

    downscale = 1
    if data[:2] == b"\xff\xd8":
        size = jpeg_size(data)
        if size is None:
            raise InvalidFrame("JPEG header has no frame size (corrupt or truncated JPEG)")
        # A complete JPEG has its end-of-image marker after the last start-of-scan (inside
        # scan data 0xFF is always stuffed, so neither marker can appear there by chance;
        # trailing bytes some cameras append after EOI are fine). A truncated one would be
        # decoded by libjpeg with the missing rows filled grey: half a face, featurized.
        if data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda") or b"\xff\xda" not in data:
            raise InvalidFrame("truncated JPEG (no end-of-image marker after the last scan)")
        width, height = size
        _check_size(width, height, limits)
        if width * height > limits.max_header_pixels:
            raise InvalidFrame(
                f"image too large ({width}x{height}); limit {limits.max_header_pixels} pixels"
            )
        while width * height > limits.max_pixels * downscale * downscale and downscale < 8:
            downscale *= 2
        if width * height > limits.max_pixels * downscale * downscale:
            raise InvalidFrame(f"image too large ({width}x{height}) even at 1/8 scale")
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        size = png_size(data)
        if size is None:
            raise InvalidFrame("PNG header is corrupt")
        width, height = size
        _check_size(width, height, limits)
        if width * height > limits.max_pixels:
            raise InvalidFrame(
                f"image too large ({width}x{height}); PNG limit {limits.max_pixels} pixels"
            )
    else:
        raise InvalidFrame("not a JPEG or PNG image (unrecognised file signature)")

    flag = _imread_flag(want_color, downscale)
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, flag)
    except cv2.error as exc:  # pragma: no cover - OpenCV reports most failures by returning None
        raise InvalidFrame(f"could not decode image: {exc}") from exc
    if img is None:
        raise InvalidFrame("could not decode image (corrupt data)")
    if want_color:
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return Frame(gray=cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), bgr=img, downscale=downscale)
    return Frame(gray=img, bgr=None, downscale=downscale)


def _imread_flag(want_color: bool, downscale: int) -> int:
    if want_color:
        return {
            1: cv2.IMREAD_COLOR,
            2: cv2.IMREAD_REDUCED_COLOR_2,
            4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8,
        }[downscale]
    return {
        1: cv2.IMREAD_GRAYSCALE,
        2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
        4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
        8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
    }[downscale]


def _from_array(img: np.ndarray, want_color: bool, limits: FrameLimits) -> Frame:
    if img.dtype != np.uint8:
        raise InvalidFrame(f"image array must be uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))):
        raise InvalidFrame(f"image array must be (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    height, width = img.shape[:2]
    _check_size(width, height, limits)
    downscale = 1
    while width * height > limits.max_pixels * downscale * downscale and downscale < 8:
        downscale *= 2
    if width * height > limits.max_pixels * downscale * downscale:
        raise InvalidFrame(f"image too large ({width}x{height}) even at 1/8 scale")
    if downscale > 1:
        img = cv2.resize(
            img, (width // downscale, height // downscale), interpolation=cv2.INTER_AREA
        )
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    img = np.ascontiguousarray(img)
    if img.ndim == 2:
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if want_color else None
        return Frame(gray=img, bgr=bgr, downscale=downscale)
    return Frame(
        gray=cv2.cvtColor(img, cv2.COLOR_BGR2GRAY),
        bgr=img if want_color else None,
        downscale=downscale,
    )
