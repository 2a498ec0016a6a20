"""Feature detectors that work on any grey or colour numpy image, a real camera's frame included.

``Detector.from_problem(problem).detect(image)`` gives the (n, 2) image pixels of the target's
points in [target] order, NaN for a point not found (DESIGN §3c). The pixels are where the points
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
  nearest prediction.
- ``corners``: the seed's structure-tensor corners (``corners.py``), tracked frame to frame.

Detectors keep the last frame's result and search near it (a missing point is predicted from the
others by the affine map that takes the expected start view onto them); with no history they start
from the start view that the calibrated model expects. A point whose prediction lies outside the
image, or which is not found near it, is NaN: never guessed.
"""

from __future__ import annotations

import math
import statistics

import cv2
import numpy as np

from ..errors import ProblemError
from ..problem import Problem
from .lens import distort_pixels, lens_for
from .patterns import _marker_cells, planar_target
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
        if kind == "aruco":
            return ArucoMarkerDetector(problem)
        if kind == "dots":
            return DotsDetector(problem)
        if kind == "corners":
            from .corners import CornerDetector

            return CornerDetector(problem)
        raise ProblemError(problem.source, "perception.detector",
                           f"expected one of aruco, dots, corners, got {kind!r}")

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


class DotsDetector(Detector):
    """Dark discs on a light ground: blob centroids (grey-level weighted), matched by nearest prediction."""

    name = "dots"

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem)
        if problem.perception.pattern != "dots":
            raise ProblemError(problem.source, "perception.detector", "'dots' needs perception.pattern = 'dots'")
        self.radius_m = problem.perception.dot_radius_m
        pts = planar_target(problem).points_p
        self._plane_dist = np.linalg.norm(pts[:, None] - pts[None], axis=2).tolist()
        self._dilate = np.ones((5, 5), np.uint8)
        self._ramp = np.arange(max(self.width, self.height), dtype=float)  # pixel indices, for the centroids
        self._reference_scale = self._scale(self.reference)

    def _scale(self, guesses: np.ndarray) -> float:
        """Pixels per metre on the target near the guesses (median over the pairs of points)."""
        pts = [(i, u, v) for i, (u, v) in enumerate(np.asarray(guesses, dtype=float).tolist())
               if math.isfinite(u) and math.isfinite(v)]
        if len(pts) < 2:
            return self._reference_scale
        return statistics.median(math.hypot(u - u2, v - v2) / self._plane_dist[i][j]
                                 for k, (i, u, v) in enumerate(pts) for j, u2, v2 in pts[k + 1:])

    def _detect(self, grey: np.ndarray, guesses: np.ndarray) -> np.ndarray:
        out = np.full((self.n, 2), np.nan)
        usable = self._inside(guesses, BORDER_PX)
        if not usable.any():
            return out
        r_px = max(self.radius_m * self._scale(guesses), 1.0)
        x0, y0, x1, y1 = self._box(guesses[usable], 3.0 * r_px + 8)
        patch = grey[y0:y1, x0:x1]
        lo, hi = _percentiles_u8(patch[::2, ::2], (1.0, 99.0))
        if hi - lo < 20.0:
            return out
        thr = 0.5 * (lo + hi)
        # dark pixels: grey < thr (for 8-bit values, <= ceil(thr) - 1)
        _, dark = cv2.threshold(patch, math.ceil(thr) - 1, 1, cv2.THRESH_BINARY_INV)
        ph, pw = patch.shape
        area_lo, area_hi = np.pi * r_px * r_px * 0.3, np.pi * r_px * r_px * 3.0
        weight = np.clip(hi - np.arange(256.0), 0.0, hi - lo)  # of each grey level: how dark, up to the contrast
        cands = []
        for x, y, w, h, first in _components(dark, area_lo):
            if x == 0 or y == 0 or x + w >= pw or y + h >= ph:
                continue  # not a whole dot: cut by the search region
            if x0 + x < BORDER_PX or y0 + y < BORDER_PX or x0 + x + w > self.width - BORDER_PX \
                    or y0 + y + h > self.height - BORDER_PX:
                continue  # cut by the image border: its centroid would be biased
            sl = (slice(max(0, y - 2), min(ph, y + h + 2)), slice(max(0, x - 2), min(pw, x + w + 2)))
            # the component labelled in its own window (it lies inside its box): its area and pixels
            _, labels, stats, _ = cv2.connectedComponentsWithStats(dark[sl], connectivity=8, ltype=cv2.CV_16U)
            k = int(labels[first[1] - sl[0].start, first[0] - sl[1].start])
            if not area_lo <= int(stats[k, cv2.CC_STAT_AREA]) <= area_hi:
                continue  # too small or large for a dot
            mask = cv2.dilate((labels == k).view(np.uint8), self._dilate)  # 0 / 1
            wgt = weight[patch[sl]] * mask
            cols, rows = wgt.sum(axis=0), wgt.sum(axis=1)
            total = float(cols.sum())
            if total <= 0.0:
                continue
            cands.append((float(cols @ self._ramp[sl[1]]) / total + x0, float(rows @ self._ramp[sl[0]]) / total + y0))
        if not cands:
            return out
        return _match_nearest(guesses, cands, usable, _gate(guesses, usable))


def _components(binary: np.ndarray, min_area: float) -> list[tuple[int, int, int, int, tuple[int, int]]]:
    """(x, y, w, h, first pixel (u, v)) of the 8-connected components of a 0/1 image whose box holds
    ``min_area`` pixels, in the order of their first pixel row by row.

    From the components' outer boundaries (``findContours``, 5x cheaper than labelling the image): each
    component has one, traced from its first pixel, nested ones included (RETR_CCOMP: holes are the
    second level), and its bounding rectangle is the component's.
    """
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hierarchy is None:
        return []
    out = []
    for contour, parent in zip(contours, hierarchy[0, :, 3].tolist(), strict=True):
        if parent != -1:
            continue  # a hole's boundary
        x, y, w, h = cv2.boundingRect(contour)
        if w * h >= min_area:
            u, v = contour[0, 0].tolist()
            out.append((v, u, x, y, w, h))
    out.sort()
    return [(x, y, w, h, (u, v)) for v, u, x, y, w, h in out]


def _percentiles_u8(values: np.ndarray, qs: tuple[float, ...]) -> tuple[float, ...]:
    """``np.percentile(values, qs)`` (linear interpolation) of 8-bit values, from their histogram."""
    values = np.asarray(values, dtype=np.uint8)
    if values.size < 2 ** 24:  # (counts exact in calcHist's float32)
        hist = cv2.calcHist([np.ascontiguousarray(values)], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    else:
        hist = np.bincount(values.ravel(), minlength=256)
    cum = np.cumsum(hist)
    n = int(cum[-1])
    out = []
    for q in qs:
        pos = q / 100.0 * (n - 1)
        i = math.floor(pos)
        lo, hi = np.searchsorted(cum, [i, min(i + 1, n - 1)], side="right")  # the i-th and next order statistics
        out.append(float(lo) + (pos - i) * float(hi - lo))
    return tuple(out)


def _gate(guesses: np.ndarray, usable: np.ndarray) -> float:
    """How far a feature may be from its prediction: under half the smallest gap between predictions."""
    g = [(u, v) for u, v in np.asarray(guesses, dtype=float).tolist() if math.isfinite(u) and math.isfinite(v)]
    if len(g) < 2:
        return 20.0
    return 0.45 * min(math.hypot(u - u2, v - v2) for k, (u, v) in enumerate(g) for u2, v2 in g[k + 1:])


def _match_nearest(guesses: np.ndarray, cands: list[tuple[float, float]], usable: np.ndarray,
                   gate: float) -> np.ndarray:
    """Greedy one-to-one matching of candidates to predictions, nearest pairs first, within ``gate`` px."""
    out = np.full((len(guesses), 2), np.nan)
    pairs = sorted((math.hypot(u - cu, v - cv), i, j)
                   for i, ((u, v), use) in enumerate(zip(np.asarray(guesses, dtype=float).tolist(), usable.tolist(),
                                                         strict=True))
                   if use and math.isfinite(u) and math.isfinite(v) for j, (cu, cv) in enumerate(cands))
    taken_i: set[int] = set()
    taken_j: set[int] = set()
    for dist, i, j in pairs:  # (ties: the lower prediction, then the lower candidate, first)
        if not dist <= gate:
            break
        if i in taken_i or j in taken_j:
            continue
        out[i] = cands[j]
        taken_i.add(i)
        taken_j.add(j)
    return out
