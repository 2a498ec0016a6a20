"""Feature detectors that work on any grey or colour numpy image, a real camera's frame included.

``Detector.from_problem(problem).detect(image)`` gives the (n, 2) image pixels of the target's
points in [target] order, NaN for a point not found (docs/perception.md). The pixels are where the points
are in *this* image (through the lens); the sensor undistorts them with the controller's calibration.

- ``aruco``: OpenCV's aruco module finds the marker by its id; its 4 corners come in OpenCV's order
  (top-left, top-right, bottom-right, bottom-left), which is the [target] order. Subpixel refinement:
  ``cv2.cornerSubPix`` with a dead zone, then a line fit to each side (``refine.py``). While it is
  tracked, the last frame's corners are refined in the new frame directly (the side lines fitted
  from them, once more from the new corners if they moved farther than the edge profiles allow,
  from cornerSubPix's corners if a side did not fit), and kept only if every side fits a line, no
  corner moved more than a fraction of a cell, and the cells read through the new corners are the
  marker's bits; otherwise OpenCV detects it again (near, then anywhere).
- ``dots``: dark blobs on the light border, their grey-level weighted centroids, each matched to the
  nearest prediction (``dots.py``).
- ``corners``: the seed's structure-tensor corners (``corners.py``), tracked frame to frame.

Detectors keep the last frame's result and search near it (a missing point is predicted from the
others by the affine map that takes the expected start view onto them); with no history they start
from the start view that the calibrated model expects. A point whose prediction lies outside the
image, or which is not found near it, is NaN: never guessed.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from ..errors import ProblemError
from ..problem import Problem
from .lens import distort_pixels, lens_for
from .patterns import _marker_cells
from .refine import border_widths, cell_widths, fit_quad, has_sharp_corner, start_tolerance_px, subpix, windows_for

BORDER_PX = 2  # features nearer the image border than this are not trusted
# How far refinement may move a pixel-level marker corner (OpenCV's polygon vertices of oblique markers
# are a few px off); farther, the refinement has locked onto something else.
PLAUSIBLE_SHIFT_PX = 3.0
# A tracked marker (refined from last frame's corners, without OpenCV's detection) is accepted when no
# corner moved more than this fraction of a cell; farther, the marker is detected again.
TRACK_SHIFT_CELLS = 0.3


def as_grey(image: np.ndarray) -> np.ndarray:
    """A uint8 single-channel view/copy of ``image`` (H×W grey, or H×W×3 BGR / ×4 BGRA; other dtypes clipped)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2:
        raise ValueError(f"image: expected an H×W grey or H×W×3 colour array, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


#: detectors by ``[perception] detector`` name (filled as each subclass is defined)
DETECTORS: dict[str, type[Detector]] = {}


class Detector:
    """Finds the target's points in camera images; build it with ``Detector.from_problem(problem)``."""

    name = "base"

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.n = problem.n_points
        self.width, self.height = int(problem.camera.width), int(problem.camera.height)
        self.calibration = problem.controller_camera
        self.lens = lens_for(self.calibration)
        self.blur_px = problem.perception.blur_px  # what the detector's windows are tuned for
        cam = self.calibration
        start = problem.controller_robot.camera_pose(problem.q0)
        self.reference = distort_pixels(cam.to_pixels(cam.project(start, problem.target_points).xy), cam)
        self.last: np.ndarray | None = None
        self.before_last: np.ndarray | None = None  # the result of the frame before (for the motion)

    @classmethod
    def from_problem(cls, problem: Problem) -> Detector:
        """The detector ``problem.perception.detector`` names, set up for the problem's target and camera."""
        kind = problem.perception.detector
        detector = DETECTORS.get(kind)
        if detector is None:
            raise ProblemError(problem.source, "perception.detector",
                               f"expected one of {', '.join(DETECTORS)}, got {kind!r}")
        return detector(problem)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        # Each detector registers under its name as its module loads; vservo.perception imports them all,
        # so the registry is complete whenever any perception module is in use.
        super().__init_subclass__(**kwargs)
        DETECTORS[cls.name] = cls

    def reset(self) -> None:
        """Forget the previous frames (the next detection starts from the expected start view)."""
        self.last = None
        self.before_last = None

    def detect(self, image: np.ndarray, predicted: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) pixels of the target's points in ``image``, [target] order, NaN rows for points not found.

        ``predicted`` (n, 2; NaN rows allowed) says where to look; by default where the last two
        results' motion carries the last one (constant velocity; the last result itself for a point
        found in only one of them).
        """
        grey = as_grey(image)
        if grey.shape != (self.height, self.width):
            raise ValueError(f"image: expected {self.height}x{self.width} pixels (the problem's camera), "
                             f"got {grey.shape[0]}x{grey.shape[1]}")
        if predicted is not None:
            predicted = np.asarray(predicted, dtype=float)
            if predicted.shape != (self.n, 2):
                raise ValueError(f"predicted: expected ({self.n}, 2) pixels, got shape {predicted.shape}")
        guesses = self._complete(self._guesses(grey, predicted))
        out = self._detect(grey, guesses)
        self._after(grey, out)
        self.before_last, self.last = self.last, out.copy()
        return out

    # --- for subclasses ---------------------------------------------------------------------------
    def _guesses(self, grey: np.ndarray, predicted: np.ndarray | None) -> np.ndarray:
        if predicted is not None:
            return predicted.copy()
        if self.last is None:
            return self.reference.copy()
        guesses = self.last.copy()
        if self.before_last is not None:  # a point found in both frames moves on as it moved
            both = np.all(np.isfinite(self.last) & np.isfinite(self.before_last), axis=1)
            guesses[both] += self.last[both] - self.before_last[both]
        return guesses

    def _complete(self, guesses: np.ndarray) -> np.ndarray:
        """Predict missing rows from the others: the map that takes the reference view onto them.

        Affine from 3 or more points, a similarity (turn, scale, shift) from 2; nothing from fewer.
        """
        if np.isfinite(guesses).all():
            return guesses
        ok = np.all(np.isfinite(guesses), axis=1)
        if ok.sum() < 2:
            return guesses
        if ok.sum() == 2:
            i, j = np.flatnonzero(ok)
            r = complex(*self.reference[i]), complex(*self.reference[j])
            g = complex(*guesses[i]), complex(*guesses[j])
            if abs(r[1] - r[0]) < 1e-9:
                return guesses
            a = (g[1] - g[0]) / (r[1] - r[0])
            z = [a * (complex(*p) - r[0]) + g[0] for p in self.reference[~ok]]
            guesses[~ok] = [(w.real, w.imag) for w in z]
            return guesses
        ref = np.column_stack([self.reference, np.ones(self.n)])
        A, *_ = np.linalg.lstsq(ref[ok], guesses[ok], rcond=None)
        guesses[~ok] = ref[~ok] @ A
        return guesses

    def _inside(self, uv: np.ndarray, margin: float) -> np.ndarray:
        hi_u, hi_v = self.width - 1 - margin, self.height - 1 - margin  # (NaN compares False)
        return np.array([margin <= u <= hi_u and margin <= v <= hi_v for u, v in np.asarray(uv, dtype=float).tolist()],
                        dtype=bool)

    def _detect(self, grey: np.ndarray, guesses: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _after(self, grey: np.ndarray, found: np.ndarray) -> None:
        """Hook after each frame (trackers keep the frame)."""

    def _box(self, pts: np.ndarray, pad: float) -> tuple[int, int, int, int]:
        rows = [(u, v) for u, v in np.asarray(pts, dtype=float).tolist() if math.isfinite(u) and math.isfinite(v)]
        us, vs = [u for u, _ in rows], [v for _, v in rows]
        return (max(0, math.floor(min(us) - pad)), max(0, math.floor(min(vs) - pad)),
                min(self.width, math.ceil(max(us) + pad) + 1), min(self.height, math.ceil(max(vs) + pad) + 1))


def _marker_side(quad: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(np.roll(quad, -1, axis=0) - quad, axis=1)))


def refine_marker(grey: np.ndarray, quad: np.ndarray, detector: Detector, cells: int,
                  corner_subpix: bool = True) -> np.ndarray:
    """Subpixel corners of a marker found at pixel precision: cornerSubPix with a dead zone, then side lines.

    The side lines win where both sides fit straight lines (the corner within PLAUSIBLE_SHIFT_PX + 1
    px, or a cell, of the pixel-level one); else cornerSubPix's corner if it moved, by at most
    PLAUSIBLE_SHIFT_PX or half a cell; else NaN (a corner too near the image border, or a view too
    oblique: its pixel-level estimate is not a measurement).
    """
    return _refine_marker(grey, quad, detector, cells, corner_subpix)[0]


def _refine_marker(grey: np.ndarray, quad: np.ndarray, detector: Detector, cells: int,
                   corner_subpix: bool = True) -> tuple[np.ndarray, list[bool], float]:
    """``refine_marker``'s corners, which of them the side lines gave, and the quad's narrowest cell (px)."""
    start = np.asarray(quad, dtype=float)
    st = start.tolist()
    if not all(math.isfinite(v) for p in st for v in p):
        return np.full((len(st), 2), np.nan), [False] * len(st), math.nan
    cell = min(cell_widths(st, cells))
    if corner_subpix:
        window, zero = windows_for(cell, detector.blur_px)
        sub_a, ok_a = subpix(grey, start, window, zero)
        sub, ok_sub = sub_a.tolist(), ok_a.tolist()
        bound = max(PLAUSIBLE_SHIFT_PX, 0.5 * cell)
        for i, ((u, v), (u0, v0)) in enumerate(zip(sub, st, strict=True)):  # 0: cornerSubPix gave up
            ok_sub[i] = ok_sub[i] and 1e-4 < math.hypot(u - u0, v - v0) <= bound
    else:
        sub, ok_sub = st, [True] * len(st)
    begin = [s if ok else p for s, ok, p in zip(sub, ok_sub, st, strict=True)]
    x0, y0, x1, y1 = detector._box(start, 0.3 * cell + 8)
    lines, ok_lines = fit_quad(grey[y0:y1, x0:x1], begin, detector.lens, cells, (x0, y0))
    bound = max(PLAUSIBLE_SHIFT_PX + 1.0, cell)
    out = []
    for i, ((u, v), (u0, v0)) in enumerate(zip(lines, st, strict=True)):
        ok_lines[i] = ok_lines[i] and math.hypot(u - u0, v - v0) <= bound
        out.append(lines[i] if ok_lines[i] else sub[i] if ok_sub[i] else (math.nan, math.nan))
    return np.array(out), ok_lines, cell


class ArucoMarkerDetector(Detector):
    """The marker ``perception.marker_id`` of ``perception.dictionary``, found by OpenCV's aruco module."""

    name = "aruco"

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem)
        if problem.perception.pattern != "aruco" or self.n != 4:
            raise ProblemError(problem.source, "perception.detector",
                               "'aruco' needs perception.pattern = 'aruco' and 4 target points (its corners)")
        bits = _marker_cells(problem)
        self.cells = int(bits.shape[0])
        # the cells' centres (in cell units), the white ones first, to check a tracked marker
        jj, ii = np.mgrid[0:self.cells, 0:self.cells]
        white = bits.ravel() > 0.5
        order = np.r_[np.flatnonzero(white), np.flatnonzero(~white)]
        centres = np.column_stack([ii.ravel() + 0.5, jj.ravel() + 0.5])[order]
        self._cell_centres = centres.astype(np.float32).reshape(1, -1, 2)
        self._n_white = int(white.sum())
        k = self.cells
        self._square = np.array([[0, 0], [k, 0], [k, k], [0, k]], dtype=np.float32)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # refined here, without the inward bias
        # The light border's outline around the marker is a candidate too; OpenCV's default (0.125) merges
        # the two when the border is narrow and may keep the wrong one.
        params.minMarkerDistanceRate = 0.02
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, problem.perception.dictionary))
        self._aruco = cv2.aruco.ArucoDetector(dictionary, params)
        # Tracking: one adaptive-threshold window sized to the marker's cells instead of OpenCV's three;
        # if that misses, the three near the last position, then the whole image.
        self._params = params
        self._tracker = cv2.aruco.ArucoDetector(dictionary, params)
        self.marker_id = problem.perception.marker_id

    def _guesses(self, grey: np.ndarray, predicted: np.ndarray | None) -> np.ndarray:
        """``Detector._guesses``, but the last corners when one is sharper than MIN_CORNER_SINE: their fits are
        poorly conditioned there, and their motion would carry the tracker along its errors (edge-on)."""
        if predicted is None and self.last is not None and np.isfinite(self.last).all() \
                and has_sharp_corner(self.last.tolist()):
            return self.last.copy()
        return super()._guesses(grey, predicted)

    def _find(self, grey: np.ndarray, box: tuple[int, int, int, int], near: np.ndarray,
              scale: int = 1, window: int = 0) -> np.ndarray | None:
        """The marker's pixel-level corners in ``box``, searched on the box shrunk ``scale`` times.

        ``window`` > 0: a single adaptive-threshold window of that size (odd, px of the shrunk box).
        """
        x0, y0, x1, y1 = box
        if scale > 1:  # whole blocks of scale × scale pixels: cv2's fast integer-factor INTER_AREA
            x1, y1 = x0 + (x1 - x0) // scale * scale, y0 + (y1 - y0) // scale * scale
        crop = grey[y0:y1, x0:x1]
        if scale > 1:
            crop = cv2.resize(crop, ((x1 - x0) // scale, (y1 - y0) // scale), interpolation=cv2.INTER_AREA)
        detector = self._aruco
        if window > 0:
            self._params.adaptiveThreshWinSizeMin = self._params.adaptiveThreshWinSizeMax = window
            self._tracker.setDetectorParameters(self._params)
            detector = self._tracker
        corners, ids, _ = detector.detectMarkers(crop)
        if ids is None or len(corners) == 0:
            return None
        quads = [(c.reshape(4, 2).astype(float) + 0.5) * scale - 0.5 + (x0, y0)
                 for c, i in zip(corners, ids.ravel(), strict=True) if int(i) == self.marker_id]
        if not quads:
            return None
        known = near[np.all(np.isfinite(near), axis=1)]
        centre = known.mean(axis=0) if len(known) else np.array([x1 + x0, y1 + y0]) / 2
        return min(quads, key=lambda q: float(np.linalg.norm(q.mean(axis=0) - centre)))

    def _track(self, grey: np.ndarray, guesses: np.ndarray) -> np.ndarray | None:
        """Last frame's corners refined in this frame, if that is the marker again; else None.

        The side lines are fitted from last frame's corners; if a corner moved more than
        ``start_tolerance_px`` (the profiles were not centred enough on the edges), once more from
        the new corners, and if a side did not fit, from cornerSubPix's corners as on a detection
        (``refine_marker``). Accepted only when the side lines give all 4 corners, within
        TRACK_SHIFT_CELLS of a cell of where they were (the edge profiles then straddle the edges
        with room to spare), and the cells read through the new corners are the marker's: every
        cell that should be white lighter than every cell that should be black.
        """
        start = np.asarray(guesses, dtype=float)
        st = start.tolist()
        if not all(math.isfinite(v) for p in st for v in p):
            return None
        widths = cell_widths(st, self.cells)
        cell = min(widths)
        x0, y0, x1, y1 = self._box(start, 0.3 * cell + 8)
        crop = grey[y0:y1, x0:x1]
        corners, ok = fit_quad(crop, st, self.lens, self.cells, (x0, y0))
        if all(ok):
            moved = max(math.hypot(u - u0, v - v0) for (u, v), (u0, v0) in zip(corners, st, strict=True))
            if moved > start_tolerance_px(widths, self.blur_px):
                corners, ok = fit_quad(crop, corners, self.lens, self.cells, (x0, y0))
            quad = np.array(corners)
        else:
            quad, ok, _ = _refine_marker(grey, start, self, self.cells)
        if not all(ok):
            return None
        bound = TRACK_SHIFT_CELLS * cell
        for (u, v), (u0, v0) in zip(quad.tolist(), st, strict=True):
            if not math.hypot(u - u0, v - v0) <= bound:
                return None
        H = cv2.getPerspectiveTransform(self._square, quad.astype(np.float32))
        centres = cv2.perspectiveTransform(self._cell_centres, H)
        grey_f = cv2.remap(grey, centres, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        if not float(grey_f[:self._n_white].min()) > float(grey_f[self._n_white:].max()):
            return None
        return quad

    def _detect(self, grey: np.ndarray, guesses: np.ndarray) -> np.ndarray:
        full = (0, 0, self.width, self.height)
        quad = None
        if np.isfinite(guesses).all() and self.last is not None:
            tracked = self._track(grey, guesses)
            if tracked is not None:
                tracked[~self._inside(tracked, BORDER_PX)] = np.nan
                return tracked
            size = max(_marker_side(guesses), 8.0)
            # a large marker is found as well, and faster, in a shrunk image (cells stay >= 8 px)
            cell = float(np.min(border_widths(guesses, self.cells)))
            scale = int(np.clip(cell // 8, 1, 4))
            window = int(np.clip(1.5 * cell / scale, 5, 23)) | 1
            box = self._box(guesses, 0.4 * size + 16)
            quad = self._find(grey, box, guesses, scale, window)
            if quad is None:  # OpenCV's three windows near the last position
                quad = self._find(grey, box, guesses, scale)
        if quad is None:
            quad = self._find(grey, full, guesses)
        if quad is None:
            return np.full((self.n, 2), np.nan)
        quad = refine_marker(grey, quad, self, self.cells)
        quad[~self._inside(quad, BORDER_PX)] = np.nan
        return quad
