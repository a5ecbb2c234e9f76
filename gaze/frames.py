"""Turn untrusted input (JPEG bytes from a browser, or an array) into a grey (and colour) frame.

Every problem becomes :class:`InvalidFrame` with a reason a person can read; nothing
here allocates more than ``max_pixels`` worth of image, whatever the header claims.

JPEG input must be what a browser's ``canvas.toBlob("image/jpeg")`` makes: baseline (or
extended sequential) Huffman coding with ONE scan holding every component. The structure
is checked before libjpeg sees a byte: a progressive JPEG can repeat its scans so that
libjpeg runs each one over every block (a ~2 MB file held a decoder for minutes), and
a single-scan baseline decode costs time linear in the bytes.
"""

from __future__ import annotations

import re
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
    """Largest encoded image accepted (JPEG and PNG are refused above this, not shrunk: a
    reduced decode still reads every byte). Arrays above it are downscaled (local callers)."""
    max_header_pixels: int = 8192 * 8192
    """Kept for callers that set it; encoded images are now limited by ``max_pixels``."""
    max_jpeg_segments: int = 64
    """Marker segments allowed before the scan (a browser's JPEG has about 10); bounds the
    header walk whatever the bytes."""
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
_SEQUENTIAL_SOF = {0xC0, 0xC1}
"""Baseline and extended sequential Huffman: what browsers and webcams write."""
_NEXT_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")
"""Inside entropy-coded data a 0xFF is followed by 0x00 (stuffing), a restart marker or fill."""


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


def check_jpeg(data: bytes, max_segments: int = 64) -> tuple[int, int]:
    """(width, height) of a JPEG that has the structure of a browser's JPEG, else InvalidFrame.

    Walks the marker segments (at most `max_segments`) up to the one start-of-scan, then
    finds the next marker after the scan's data with one C-speed regex search: it must be
    the end-of-image (anything after EOI, as some cameras append, is ignored). Costs
    microseconds for any input, and decodes nothing.
    """
    n = len(data)
    i, segments, size, components = 2, 0, None, 0
    while True:
        if i + 4 > n:
            raise InvalidFrame("truncated JPEG (header ends before the scan)")
        if data[i] != 0xFF:
            raise InvalidFrame("corrupt JPEG header (expected a marker)")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        segments += 1
        if segments > max_segments:
            raise InvalidFrame(f"JPEG has more than {max_segments} header segments")
        if marker == 0xD8 or marker == 0x01 or 0xD0 <= marker <= 0xD7:
            raise InvalidFrame("corrupt JPEG header (stray marker)")
        if marker == 0xD9:
            raise InvalidFrame("JPEG ends before its scan")
        seg_len = int.from_bytes(data[i + 2 : i + 4], "big")
        if seg_len < 2 or i + 2 + seg_len > n:
            raise InvalidFrame("truncated JPEG (a header segment runs past the end)")
        if marker in _SOF_MARKERS:
            if marker not in _SEQUENTIAL_SOF:
                kind = (
                    "progressive" if marker in (0xC2, 0xC6, 0xCA, 0xCE) else "lossless/arithmetic"
                )
                raise InvalidFrame(
                    f"{kind} JPEG (SOF 0x{marker:02X}) not accepted; send a baseline JPEG "
                    "(canvas.toBlob('image/jpeg'))"
                )
            if size is not None:
                raise InvalidFrame("JPEG has more than one frame header")
            if seg_len < 8:
                raise InvalidFrame("corrupt JPEG frame header")
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            components = data[i + 9]
            if components not in (1, 3) or seg_len != 8 + 3 * components:
                raise InvalidFrame(f"JPEG with {components} components not accepted (1 or 3)")
            size = (width, height)
        if marker == 0xDA:  # start of scan
            if size is None:
                raise InvalidFrame("JPEG header has no frame size (corrupt or truncated JPEG)")
            if data[i + 4] != components:
                raise InvalidFrame(
                    "JPEG with more than one scan not accepted (its first scan does not hold "
                    "every component); send a baseline JPEG"
                )
            scan = i + 2 + seg_len
            break
        i += 2 + seg_len
    m = _NEXT_MARKER.search(data, scan)
    if m is None:
        raise InvalidFrame("truncated JPEG (no end-of-image marker after the scan)")
    if data[m.end() - 1] != 0xD9:
        raise InvalidFrame(
            "JPEG with more than one scan (or a marker inside its scan) not accepted; "
            "send a baseline JPEG"
        )
    return size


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
        width, height = check_jpeg(data, limits.max_jpeg_segments)
        _check_size(width, height, limits)
        # Refused, not decoded reduced: libjpeg's DCT scaling still reads every byte.
        if width * height > limits.max_pixels:
            raise InvalidFrame(
                f"image too large ({width}x{height}); limit {limits.max_pixels} pixels"
            )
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
