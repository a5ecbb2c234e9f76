"""Face and eye localisation with OpenCV's bundled Haar cascades, tracked between frames.

Cost is what matters here: on one core a full-frame Haar face search takes several
milliseconds even on a downscaled frame, far more than decoding a 640x480 JPEG. So
the tracker runs the cascades rarely and follows the face in between by template
matching, which is also what makes the eye positions stable enough for gaze:

* **acquire** (no track, or track lost): Haar face search on the frame downscaled to
  ``detect_width``, then a re-detection in a small window at a finer scale for an
  accurate box; the Haar eye cascade is run once on the face to find both eyes.
  The eye centres are stored relative to the face box ("anchors"), and a template
  of the eye band (both eyes and brows) is cut at a canonical scale.
* **track** (every frame): match the eye-band template in a window around the last
  position (normalised cross-correlation, coarse-to-fine, sub-pixel peak), with the
  eye openings masked out so that the face's anatomy (lids, brows, eye corners, nose
  bridge), not the moving iris, is what is matched. The template is fixed for the track
  (re-cut only after a >12% size change), so the position does not drift. The face size
  is followed too: each frame the template is also tried 4% larger or smaller
  (alternating) and the size moves toward the best of the three latest scores.
* **verify** (every ``verify_every`` frames): Haar face re-detection near the tracked
  box confirms there still is a face and corrects the face size. A match score below
  ``min_match_score`` (e.g. the face left the frame) or repeated failed verification
  drops the track; the same frame then goes through a full search. There is no periodic
  full-frame search while the track holds: it costs 10-20 ms, and a new larger face
  elsewhere in the frame is not the participant.

Why not run the Haar eye cascade every frame: its box follows the iris (about 60% of
an iris shift on the test photo), which would cancel most of the gaze signal in the
eye crops. Anchors from the face's anatomy do not; and since one acquisition's eye boxes
still carry that frame's gaze, the anchors are averaged over the stream's acquisitions.

Conventions: boxes are (x, y, w, h) floats in frame pixels; faces are square (Haar
boxes are). ``eyes[0]`` is the subject's **left** eye and ``eyes[1]`` the subject's
right eye, as in iTracker/dlib; in an unmirrored webcam image the subject's left eye
is on the image's right (larger x). Head roll is not compensated.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

Box = tuple[float, float, float, float]
Point = tuple[float, float]

# Anthropometric fall-back eye centres in face-box units (u right, v down) for a Haar
# frontal-face box, used when the eye cascade misses an eye at acquisition.
# Measured on the astronaut photo: (0.747, 0.366) and (0.253, 0.356).
DEFAULT_EYE_ANCHORS: tuple[Point, Point] = ((0.70, 0.38), (0.30, 0.38))

# The eye band used for tracking, in face-box units.
_BAND_U = (0.10, 0.90)
_BAND_V = (0.20, 0.56)
# Half-axes (face widths) of the region masked out around each eye when matching the band.
_IRIS_MASK = (0.10, 0.055)


@dataclass
class TrackerConfig:
    """Detection / tracking settings (defaults tuned for 640x480 webcam frames)."""

    face_cascade: str = "haarcascade_frontalface_default.xml"
    """Face cascade file in cv2.data.haarcascades (``default`` is the fastest of the frontal
    ones)."""
    eye_cascade: str = "haarcascade_eye.xml"
    """Eye cascade file in cv2.data.haarcascades."""
    detect_width: int = 192
    """Width the frame is downscaled to for the full-frame face search. The cascade window
    is 24 px, so the smallest face found is 24/192 = 1/8 of the frame width (80 px at 640)."""
    detect_scale_factor: float = 1.15
    """Pyramid step of the full-frame search (coarse: the box is refined afterwards). On 40
    random test frames (faces 100-210 px) 1.2 missed 3, 1.15 none, at 7 vs 9 ms."""
    refine_face_px: float = 64.0
    """Re-detection window resolution: the face is resampled to about this width."""
    refine_scale_factor: float = 1.1
    """Pyramid step of the re-detection (fine: it sets the face size)."""
    verify_every: int = 30
    """Run the Haar face check every this many tracked frames (0 = never)."""
    max_failed_verifications: int = 2
    """Drop the track after this many consecutive failed face checks."""
    canonical_px: int = 64
    """Face width (px) at which the eye-band template is cut and matched."""
    search_margin: float = 0.25
    """How far (face widths) the template is searched around the last position: the largest
    head movement between two frames that is followed without re-detection."""
    min_match_score: float = 0.75
    """Normalised cross-correlation below which the track is considered lost. Measured: a
    moving face (+-10% size, any gaze, noise, JPEG 70) scores >= 0.89; after the face has
    left, 25 skimage scenes score <= 0.68 at the old position (0.29 for a plain wall)."""
    size_smoothing: float = 0.3
    """Weight of a new Haar face size in the running face-size estimate."""
    scale_step: float = 0.04
    """Relative size step of the per-frame scale search (0 = size only from the Haar checks)."""
    scale_gain: float = 0.5
    """Damping of the per-frame size update (fraction of the parabola-vertex step taken)."""
    rebuild_size_change: float = 0.12
    """Re-cut the template when the face size changed by more than this fraction."""
    eye_face_px: int = 112
    """Face width at which the eye cascade runs (its window is 20 px)."""
    min_neighbors: int = 3
    """minNeighbors of the Haar searches."""
    anchor_memory: int = 20
    """Eye anchors are the running mean of the eye cascade over about this many acquisitions."""


@dataclass(frozen=True)
class FaceObservation:
    """Where the face and eyes are in one frame."""

    box: Box
    """Face box (x, y, w, h), frame pixels."""
    eyes: tuple[Point, Point]
    """Centres of the subject's left and right eye, frame pixels."""
    eyes_detected: int
    """How many eyes the eye cascade found when this track's anchors were set (0-2)."""
    match_score: float
    """Template match score of this frame (1.0 on the acquiring frame)."""
    event: str
    """'acquired', 'tracked' or 'verified': what the tracker did on this frame."""


_per_thread = threading.local()


def load_cascade(name: str) -> cv2.CascadeClassifier:
    """A cascade that ships with opencv-python (cv2.data.haarcascades), loaded once per thread.

    Loading takes ~30 ms, so cascades are shared between trackers; but one CascadeClassifier
    must not run detectMultiScale in two threads at once (the server may process several
    participants' frames in a thread pool), hence one copy per thread.
    """
    cache = getattr(_per_thread, "cascades", None)
    if cache is None:
        cache = _per_thread.cascades = {}
    cascade = cache.get(name)
    if cascade is None:
        path = cv2.data.haarcascades + name
        cascade = cv2.CascadeClassifier(path)
        if cascade.empty():
            raise FileNotFoundError(f"OpenCV Haar cascade not found or unreadable: {path}")
        cache[name] = cascade
    return cascade


def _affine_to(box: Box, out_px: float, u0: float = 0.0, v0: float = 0.0) -> np.ndarray:
    """Affine map from frame pixels to a canonical face image where the face is ``out_px``
    wide and face-box point (u0, v0) maps to the origin."""
    x, y, w, _ = box
    k = out_px / w
    return np.array([[k, 0.0, -k * (x + u0 * w)], [0.0, k, -k * (y + v0 * w)]], dtype=np.float64)


class Pyramid:
    """A grey frame with lazily built 1/2, 1/4, ... levels (INTER_AREA), so that resampling a
    face to a small canonical size averages pixels instead of aliasing (warpAffine does not)."""

    def __init__(self, gray: np.ndarray):
        self.levels = [gray]

    def level(self, i: int) -> np.ndarray:
        while len(self.levels) <= i:
            top = self.levels[-1]
            h, w = top.shape[:2]
            if min(h, w) < 16:
                break
            self.levels.append(cv2.resize(top, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
        return self.levels[min(i, len(self.levels) - 1)]

    def warp(self, affine: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """cv2.warpAffine of the frame (affine maps frame px -> output px), from the coarsest
        level that still has at least the output's resolution."""
        k = float(np.hypot(affine[0, 0], affine[1, 0]))
        lvl = 0
        while k * 2 ** (lvl + 1) <= 1.0 and lvl < 4:
            lvl += 1
        img = self.level(lvl)
        lvl = len(self.levels) - 1 if img is self.levels[-1] else lvl
        if lvl > 0:
            # level pixel i covers frame pixels [i*s, (i+1)*s): frame x = s * x_l + (s - 1) / 2
            s = float(2**lvl)
            to_frame = np.array([[s, 0.0, (s - 1) / 2], [0.0, s, (s - 1) / 2], [0.0, 0.0, 1.0]])
            affine = affine @ to_frame
        return cv2.warpAffine(
            img, affine, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )


def subpixel_peak(res: np.ndarray) -> tuple[float, float, float]:
    """(x, y, value) of the maximum of a correlation map, refined by a parabola fit."""
    _, max_val, _, (mx, my) = cv2.minMaxLoc(res)
    fx, fy = float(mx), float(my)
    h, w = res.shape
    if 0 < mx < w - 1:
        left, mid, right = res[my, mx - 1], res[my, mx], res[my, mx + 1]
        den = left - 2 * mid + right
        if den < 0:
            fx += float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))
    if 0 < my < h - 1:
        up, mid, down = res[my - 1, mx], res[my, mx], res[my + 1, mx]
        den = up - 2 * mid + down
        if den < 0:
            fy += float(np.clip(0.5 * (up - down) / den, -0.5, 0.5))
    return fx, fy, float(max_val)


class FaceTracker:
    """Stateful face/eye tracker for one camera stream (one participant). Cheap to create."""

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        load_cascade(self.config.face_cascade)  # fail early on a bad cascade name
        load_cascade(self.config.eye_cascade)
        self.reset()

    @property
    def _face(self) -> cv2.CascadeClassifier:
        return load_cascade(self.config.face_cascade)

    @property
    def _eye(self) -> cv2.CascadeClassifier:
        return load_cascade(self.config.eye_cascade)

    def reset(self) -> None:
        """Forget the face entirely (e.g. a new participant): track and learnt eye anchors."""
        # Running sums of the eye cascade's anchors over this stream's acquisitions.
        self._anchor_sum = np.zeros((2, 2))
        self._anchor_count = np.zeros(2)
        self._anchors: tuple[Point, Point] = DEFAULT_EYE_ANCHORS
        self._eyes_detected = 0
        self._drop_track()

    def _drop_track(self) -> None:
        """Lose the track (next frame does a full search) but keep the learnt eye anchors."""
        self._box: Box | None = None
        self._template: np.ndarray | None = None
        self._mask: np.ndarray | None = None
        self._template_half: np.ndarray | None = None
        self._mask_half: np.ndarray | None = None
        self._template_w = 0.0
        self._since_verify = 0
        self._failed_verifications = 0
        self._scale_flip = True
        self._scale_scores: list[float | None] = [None, None]

    @property
    def tracking(self) -> bool:
        return self._box is not None

    @property
    def anchor_samples(self) -> tuple[int, int]:
        """How many eye-cascade detections the current eye anchors average (left, right eye)."""
        return int(self._anchor_count[0]), int(self._anchor_count[1])

    # ------------------------------------------------------------------ public
    def update(self, frame: np.ndarray | Pyramid) -> FaceObservation | None:
        """Locate the face in this frame ((H, W) uint8 or its Pyramid); None when there is no
        face."""
        gray = frame if isinstance(frame, Pyramid) else Pyramid(frame)
        if self._box is not None:
            obs = self._track(gray)
            if obs is not None:
                return obs
            self._drop_track()
        return self._acquire(gray)

    # ------------------------------------------------------------------ stages
    def _acquire(self, gray: Pyramid) -> FaceObservation | None:
        cfg = self.config
        height, width = gray.levels[0].shape
        k = min(1.0, cfg.detect_width / width)
        small = cv2.resize(
            gray.level(int(np.log2(1 / k)) if k < 1 else 0),
            (round(width * k), round(height * k)),
            interpolation=cv2.INTER_AREA,
        )
        faces, votes = self._face.detectMultiScale2(
            small,
            scaleFactor=cfg.detect_scale_factor,
            minNeighbors=cfg.min_neighbors,
            minSize=(24, 24),
        )
        if len(faces) == 0:
            return None
        # The participant's face: the candidate most windows voted for (the largest one can be
        # a false positive in the background); it must also re-detect at the finer scale.
        order = sorted(range(len(faces)), key=lambda i: (-int(votes[i]), -int(faces[i][2])))
        box = None
        for i in order[:3]:
            fx, fy, fw, fh = faces[i]
            coarse: Box = (fx / k, fy / k, fw / k, fh / k)
            box = self._redetect(gray, coarse)
            if box is not None:
                break
        if box is None:
            fx, fy, fw, fh = faces[order[0]]
            box = (fx / k, fy / k, fw / k, fh / k)
        self._box = box
        found, self._eyes_detected = self._find_eyes(gray, box)
        self._update_anchors(found)
        self._cut_template(gray, box)
        self._since_verify = 0
        self._failed_verifications = 0
        return self._observation(1.0, "acquired")

    def _match(
        self, gray: Pyramid, box: Box, margin: float, coarse: bool = False
    ) -> tuple[Box, float]:
        """Find the eye-band template within ``margin`` canonical pixels of ``box`` (whose width
        sets the scale): the box moved to the best match, and its normalised cross-correlation.
        ``coarse`` matches at half the canonical resolution (4x fewer pixels, 4x fewer shifts)."""
        c = self.config.canonical_px / (2 if coarse else 1)
        template, mask = (
            (self._template_half, self._mask_half) if coarse else (self._template, self._mask)
        )
        assert template is not None
        th, tw = template.shape
        # Search window: the template's region grown by the margin, in canonical pixels.
        affine = _affine_to(box, c, _BAND_U[0], _BAND_V[0])
        affine[:, 2] += margin
        window = gray.warp(affine, (int(tw + 2 * margin), int(th + 2 * margin)))
        res = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED, mask=mask)
        res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
        px, py, score = subpixel_peak(res)
        k = box[2] / c
        return (box[0] + (px - margin) * k, box[1] + (py - margin) * k, box[2], box[3]), score

    def _locate(self, gray: Pyramid, box: Box) -> tuple[Box, float]:
        """Coarse-to-fine template search: the whole ``search_margin`` at half resolution, then
        +-3 px at full canonical resolution around the coarse peak."""
        half_margin = float(round(self.config.search_margin * self.config.canonical_px / 2))
        box, score = self._match(gray, box, half_margin, coarse=True)
        if not np.isfinite(score) or score < self.config.min_match_score - 0.1:
            return box, score
        return self._match(gray, box, 3.0)

    def _track(self, gray: Pyramid) -> FaceObservation | None:
        cfg = self.config
        assert self._box is not None
        box, score = self._locate(gray, self._box)
        if not np.isfinite(score) or score < cfg.min_match_score:
            return None
        if cfg.scale_step > 0:
            box = self._track_scale(gray, box, score)
        self._box = box
        event = "tracked"
        self._since_verify += 1
        if cfg.verify_every and self._since_verify >= cfg.verify_every:
            self._since_verify = 0
            if not self._verify(gray):
                return None if self._box is None else self._observation(score, "tracked")
            event = "verified"
        elif abs(self._box[2] / self._template_w - 1) > cfg.rebuild_size_change:
            self._cut_template(gray, self._box)
        return self._observation(score, event)

    def _track_scale(self, gray: Pyramid, box: Box, score: float) -> Box:
        """Follow the face size between Haar checks: each frame also tries the template one
        ``scale_step`` larger or smaller (alternating) and keeps a parabola fit of the three
        latest scores over log-size; the size moves a damped step toward its vertex."""
        cfg = self.config
        sign = 1.0 if self._scale_flip else -1.0
        self._scale_flip = not self._scale_flip
        x, y, w, _ = box
        w_alt = w * (1 + sign * cfg.scale_step)
        cx, cy = x + w / 2, y + w / 2
        _, alt_score = self._match(gray, (cx - w_alt / 2, cy - w_alt / 2, w_alt, w_alt), 2.0)
        self._scale_scores[1 if sign > 0 else 0] = alt_score
        lo, hi = self._scale_scores
        if lo is None or hi is None:
            return box
        den = lo - 2 * score + hi
        if den >= 0:  # not a maximum: step toward the better side
            vertex = 0.5 if hi > lo else -0.5
        else:
            vertex = float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))
        new_w = w * (1 + cfg.scale_step) ** (cfg.scale_gain * vertex)
        return (cx - new_w / 2, cy - new_w / 2, new_w, new_w)

    def _verify(self, gray: Pyramid) -> bool:
        """Haar check near the tracked box; smooths the face size. False = track dropped."""
        cfg = self.config
        assert self._box is not None
        found = self._redetect(gray, self._box)
        if found is None:
            self._failed_verifications += 1
            if self._failed_verifications >= cfg.max_failed_verifications:
                self._drop_track()
                return False
            return True
        self._failed_verifications = 0
        x, y, w, _ = self._box
        cx, cy = x + w / 2, y + w / 2
        hx, hy, hw, _ = found
        if np.hypot(hx + hw / 2 - cx, hy + hw / 2 - cy) > 0.2 * w:
            # Template and detector disagree: trust the detector, start a fresh track.
            self._drop_track()
            return False
        # Keep the tracked centre (precise), take a smoothed size from the detector.
        new_w = (1 - cfg.size_smoothing) * w + cfg.size_smoothing * hw
        self._box = (cx - new_w / 2, cy - new_w / 2, new_w, new_w)
        if abs(new_w / self._template_w - 1) > cfg.rebuild_size_change:
            self._cut_template(gray, self._box)
        return True

    def _redetect(self, gray: Pyramid, box: Box) -> Box | None:
        """Haar face search in a window around ``box``, at a resolution where the face is
        ``refine_face_px`` wide; returns the box closest in size/position, or None."""
        cfg = self.config
        r = cfg.refine_face_px
        pad = 0.35  # window = box grown by this many face widths on each side
        affine = _affine_to(box, r, -pad, -pad)
        side = int(round(r * (1 + 2 * pad)))
        window = gray.warp(affine, (side, side))
        faces = self._face.detectMultiScale(
            window,
            scaleFactor=cfg.refine_scale_factor,
            minNeighbors=cfg.min_neighbors,
            minSize=(int(r * 0.75), int(r * 0.75)),
            maxSize=(int(r * 1.33), int(r * 1.33)),
        )
        if len(faces) == 0:
            return None
        centre = r * (0.5 + pad)
        fx, fy, fw, _ = min(
            faces, key=lambda f: abs(f[0] + f[2] / 2 - centre) + abs(f[1] + f[3] / 2 - centre)
        )
        k = box[2] / r
        x0, y0 = box[0] - pad * box[2], box[1] - pad * box[2]
        return (x0 + fx * k, y0 + fy * k, fw * k, fw * k)

    def _find_eyes(self, gray: Pyramid, box: Box) -> tuple[list[Point | None], int]:
        """Eye cascade on the upper face: each eye's centre in face-box units (None if not
        found), and how many were found."""
        cfg = self.config
        e = cfg.eye_face_px
        face = gray.warp(_affine_to(box, e), (e, int(e * 0.62)))
        anchors: list[Point | None] = [None, None]
        found = 0
        for i, (u_exp, v_exp) in enumerate(DEFAULT_EYE_ANCHORS):
            x0 = 0 if u_exp < 0.5 else e // 2 - int(0.05 * e)
            half = face[:, x0 : x0 + int(0.55 * e)]
            eyes = self._eye.detectMultiScale(
                half,
                scaleFactor=1.1,
                minNeighbors=cfg.min_neighbors,
                minSize=(max(20, int(0.16 * e)),) * 2,
                maxSize=(int(0.42 * e),) * 2,
            )
            best, best_d = None, 0.15  # reject detections far from where an eye can be
            for ex, ey, ew, eh in eyes:
                u = (x0 + ex + ew / 2) / e
                v = (ey + eh / 2) / e
                d = float(np.hypot(u - u_exp, v - v_exp))
                if d < best_d:
                    best, best_d = (u, v), d
            if best is not None:
                anchors[i] = best
                found += 1
        return anchors, found

    def _update_anchors(self, found: list[Point | None]) -> None:
        """Average each eye's anchor over the acquisitions of this stream (at most the last
        ``anchor_memory``, as a running mean). One detection's box follows the iris by ~60%
        of its shift, so a single acquisition would tie the eye crops to the gaze of that
        moment; the mean over acquisitions at different gazes does much less so."""
        cap = self.config.anchor_memory
        anchors = []
        for i, point in enumerate(found):
            if point is not None:
                if self._anchor_count[i] >= cap:  # running mean over about the last `cap`
                    self._anchor_sum[i] *= (cap - 1) / cap
                    self._anchor_count[i] = cap - 1
                self._anchor_sum[i] += point
                self._anchor_count[i] += 1
            if self._anchor_count[i] > 0:
                anchors.append(tuple(self._anchor_sum[i] / self._anchor_count[i]))
            else:
                anchors.append(DEFAULT_EYE_ANCHORS[i])
        self._anchors = (anchors[0], anchors[1])

    def _cut_template(self, gray: Pyramid, box: Box) -> None:
        c = self.config.canonical_px
        size = (
            int(round((_BAND_U[1] - _BAND_U[0]) * c)),
            int(round((_BAND_V[1] - _BAND_V[0]) * c)),
        )
        self._template = gray.warp(_affine_to(box, c, _BAND_U[0], _BAND_V[0]), size)
        self._template_w = box[2]
        # Mask out the eye openings around the anchors: the irises move with gaze, and a match
        # that included them would follow the iris (~30% of its shift on the test photo),
        # cancelling gaze signal. Lids' outer parts, eye corners, brows and nose bridge remain.
        mask = np.full(self._template.shape, 255, dtype=np.uint8)
        for u, v in self._anchors:
            centre = (int(round((u - _BAND_U[0]) * c)), int(round((v - _BAND_V[0]) * c)))
            axes = (int(round(_IRIS_MASK[0] * c)), int(round(_IRIS_MASK[1] * c)))
            cv2.ellipse(mask, centre, axes, 0, 0, 360, 0, thickness=-1)
        self._mask = mask
        half = (max(8, size[0] // 2), max(4, size[1] // 2))
        self._template_half = cv2.resize(self._template, half, interpolation=cv2.INTER_AREA)
        self._mask_half = cv2.resize(mask, half, interpolation=cv2.INTER_NEAREST)

    def _observation(self, score: float, event: str) -> FaceObservation:
        assert self._box is not None
        x, y, w, _ = self._box
        eyes = tuple((x + u * w, y + v * w) for u, v in self._anchors)
        return FaceObservation(
            box=self._box,
            eyes=eyes,
            eyes_detected=self._eyes_detected,
            match_score=score,
            event=event,
        )
