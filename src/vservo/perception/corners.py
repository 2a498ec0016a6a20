"""The seed's corner detector (§11.3), written out: the structure tensor and its smaller eigenvalue.

At each pixel, M = Σ_window [[I_u², I_u I_v], [I_u I_v, I_v²]] sums the image gradient's outer
product over a window; a corner is where both eigenvalues of M are large, i.e. where the smaller
one, λ_min = (a + c)/2 − √(((a − c)/2)² + b²), is (the Shi–Tomasi response). The gradient is the 3×3
Sobel operator and the window a box, scaled as OpenCV's ``cornerMinEigenVal`` scales them so the
two responses can be compared (tests/test_perception_corners.py); the sums are one compiled pass
(``_tensor_sums``: running window sums along rows, then columns).

``CornerDetector`` finds the 4 outer corners of the target's marker: it tracks last frame's corners
into the new frame with pyramidal Lucas–Kanade (``cv2.calcOpticalFlowPyrLK``, checked forwards and
backwards; on one level, in a small tile per corner, after a frame that moved little), takes the
non-maximum-suppressed λ_min peak nearest each prediction, refines it with ``cv2.cornerSubPix`` and,
when all four are found, fits the marker's sides (``refine.refine_quad``).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from ..errors import ProblemError
from ..problem import Problem
from .compiled import compiled
from .detectors import BORDER_PX, Detector, refine_marker
from .patterns import _marker_cells
from .refine import cell_widths, subpix, windows_for

QUALITY = 0.1  # a peak must reach this fraction of the strongest response near the prediction
MIN_RESPONSE = 1e-4  # ... and this absolute λ_min (image in [0, 1], OpenCV's scaling)
LK_WINDOW = (15, 15)  # pyramidal Lucas-Kanade: window, pyramid levels, stopping rule
LK_LEVELS = 2
LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
LK_BACKTRACK_PX = 0.5  # forward-backward tracking must return within this of where it started
# Lucas-Kanade sees the frames this far around the last corners: the coarsest level's half window
# (7 px of 4 px), as much again of motion it can follow, and the pyramid's border
LK_MARGIN_PX = 72
# When last frame's corners moved at most this fraction of the half window, the corners are tracked on
# one level, each in its own tile (a half window and as much motion, plus the derivatives' border,
# around it): single-level tracking follows 10 px motions on rendered 20 px cells (the window spans
# the corner). A corner not tracked there (status, backtracking, leaving its tile) sends the frame to
# the pyramids.
LK_FLAT_MOTION = 0.5
LK_TILE_HALF_PX = 2 * (LK_WINDOW[0] // 2) + 4
# The motion model: between two frames the marker's four corners move as one plane, which over a frame
# is an affine map to well under a pixel. Tracked corners that leave more than this of residual (one of
# them snapped to a wrong peak after a jump), or a corner lost, send the frame to a full detection.
JUMP_RESIDUAL_PX = 0.25  # a single corner off by d leaves about d / 4 on a square: d >= 1 px is caught
FULL_AGREE_PX = 3.0  # refined corners of a full detection stay this close to OpenCV's pixel-level ones


def motion_residual_px(before: np.ndarray, after: np.ndarray) -> float:
    """Largest distance (px) of a corner in ``after`` from the affine map that best takes ``before``
    onto ``after`` (4 corners: 8 equations, 6 unknowns; 0 for a motion of the plane that is affine;
    infinite when a corner is missing)."""
    a = np.column_stack([np.asarray(before, dtype=float), np.ones(len(before))])
    b = np.asarray(after, dtype=float)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return math.inf
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    return float(np.max(np.linalg.norm(a @ sol - b, axis=1)))


@compiled()
def _reflect(i: int, n: int) -> int:
    """Index i of a length-n axis extended by mirroring without repeating the edge (BORDER_REFLECT_101)."""
    if n == 1:
        return 0
    period = 2 * (n - 1)
    i = abs(i) % period
    return period - i if i >= n else i


@compiled()
def _tensor_sums(images: np.ndarray, block: int, scale: float, out: np.ndarray) -> None:
    """``out`` (3, k, H, W) = Σ I_u², Σ I_u I_v, Σ I_v² over a block × block window of each of k images
    (k, H, W): I_u, I_v the 3×3 Sobel derivatives times ``scale``, borders mirrored (REFLECT_101) for
    the derivatives and again for the window, as OpenCV's corner functions do. The window sums run
    along rows, then along columns, each as a running sum."""
    k, h, w = images.shape
    r = block // 2
    up = np.array([_reflect(i - 1, h) for i in range(h)])
    down = np.array([_reflect(i + 1, h) for i in range(h)])
    left = np.array([_reflect(j - 1, w) for j in range(w)])
    right = np.array([_reflect(j + 1, w) for j in range(w)])
    rows = np.array([_reflect(i - r, h) for i in range(h + 2 * r)])  # the window's padded rows and columns
    cols = np.array([_reflect(j - r, w) for j in range(w + 2 * r)])
    grad = np.empty((2, h, w))
    prod = np.empty((3, w + 2 * r))
    across = np.empty((3, h + 2 * r, w))  # the products summed along each padded row's windows
    for n in range(k):
        img = images[n]
        for i in range(h):
            above, row, below = img[up[i]], img[i], img[down[i]]
            for j in range(w):
                jl, jr = left[j], right[j]
                a, b, c = float(above[jl]), float(above[j]), float(above[jr])
                d, f = float(row[jl]), float(row[jr])
                g, m, q = float(below[jl]), float(below[j]), float(below[jr])
                grad[0, i, j] = scale * ((c - a) + 2.0 * (f - d) + (q - g))
                grad[1, i, j] = scale * ((g - a) + 2.0 * (m - b) + (q - c))
        for p in range(h + 2 * r):
            i = rows[p]
            for t in range(w + 2 * r):
                x, y = grad[0, i, cols[t]], grad[1, i, cols[t]]
                prod[0, t], prod[1, t], prod[2, t] = x * x, x * y, y * y
            for e in range(3):
                run = 0.0
                for t in range(block):
                    run += prod[e, t]
                across[e, p, 0] = run
                for j in range(1, w):
                    run += prod[e, j + block - 1] - prod[e, j - 1]
                    across[e, p, j] = run
        for e in range(3):  # down the columns, a row of running sums at a time
            column = out[e, n]
            column[0, :] = 0.0
            for p in range(block):
                column[0, :] += across[e, p]
            for i in range(1, h):
                for j in range(w):
                    column[i, j] = column[i - 1, j] + across[e, i + block - 1, j] - across[e, i - 1, j]


@compiled()
def _lambda_min(a: float, b: float, c: float) -> float:
    """The smaller eigenvalue of the symmetric 2×2 matrix [[a, b], [b, c]]."""
    half = 0.5 * (a - c)
    return 0.5 * (a + c) - math.sqrt(half * half + b * b)


@compiled()
def _lambda_min_map(sums: np.ndarray, out: np.ndarray) -> None:
    """``out`` (k, H, W) = λ_min of the structure tensors ``sums`` (3, k, H, W)."""
    for n in range(sums.shape[1]):
        for i in range(sums.shape[2]):
            for j in range(sums.shape[3]):
                out[n, i, j] = _lambda_min(sums[0, n, i, j], sums[1, n, i, j], sums[2, n, i, j])


@compiled()
def _nearest_peaks(images: np.ndarray, block: int, scale: float, edge: int, quality: float, floor: float,
                   near: np.ndarray, radius: float, out: np.ndarray) -> None:
    """``out[n]`` = the (u, v) of image n's corner peak nearest ``near[n]`` within ``radius``, else NaN.

    A peak is a pixel at least ``edge`` from the image's border whose λ_min (float32, as OpenCV's
    dilation compares it) is the largest of its 3×3 neighbourhood and at least max(``floor``,
    ``quality`` × the image's largest λ_min); the first of equally near peaks, row by row, wins.
    """
    k, h, w = images.shape
    sums = np.empty((3, k, h, w))
    _tensor_sums(images, block, scale, sums)
    resp = np.zeros((h, w), np.float32)
    for n in range(k):
        top = -np.inf
        for i in range(h):
            for j in range(w):
                lam = _lambda_min(sums[0, n, i, j], sums[1, n, i, j], sums[2, n, i, j])
                top = max(top, lam)
                resp[i, j] = np.float32(lam) if edge <= i < h - edge and edge <= j < w - edge else np.float32(0.0)
        least = np.float32(max(floor, quality * top))
        best, bu, bv = np.inf, np.nan, np.nan
        for i in range(edge, h - edge):
            for j in range(edge, w - edge):
                r = resp[i, j]
                if r < least:
                    continue
                peak = True
                for di in range(-1, 2):
                    for dj in range(-1, 2):
                        if resp[i + di, j + dj] > r:
                            peak = False
                if peak:
                    d = math.sqrt((j - near[n, 0]) ** 2 + (i - near[n, 1]) ** 2)
                    if d < best:
                        best, bu, bv = d, float(j), float(i)
        if best <= radius:
            out[n, 0], out[n, 1] = bu, bv
        else:
            out[n, 0], out[n, 1] = np.nan, np.nan


def _tensors(images: np.ndarray, block: int, scale: float) -> np.ndarray:
    """(3, k, H, W): Σ I_u², Σ I_u I_v, Σ I_v² of k images (k, H, W) (borders reflected, OpenCV's REFLECT_101)."""
    out = np.empty((3,) + images.shape)
    _tensor_sums(np.ascontiguousarray(images), block, float(scale), out)
    return out


def _check_block(block_size: int) -> None:
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size: expected an odd window size >= 1, got {block_size}")


def _scale(image: np.ndarray, block_size: int) -> float:
    return 1.0 / (4.0 * block_size * (255.0 if np.asarray(image).dtype == np.uint8 else 1.0))


def structure_tensor(image: np.ndarray, block_size: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Σ I_u², Σ I_u I_v, Σ I_v²) over a ``block_size`` window at every pixel of a grey image.

    Gradients by the 3×3 Sobel operator on the image scaled to [0, 1] (uint8) and divided by
    4·block_size, as OpenCV's corner functions do.
    """
    _check_block(block_size)
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image: expected a 2-D grey image, got shape {img.shape}")
    a, b, c = _tensors(img[None], block_size, _scale(image, block_size))[:, 0]
    return a, b, c


def _min_eigenvalues(images: np.ndarray, block_size: int, scale: float) -> np.ndarray:
    out = np.empty(images.shape)
    _lambda_min_map(_tensors(images, block_size, scale), out)
    return out


def min_eigenvalue(image: np.ndarray, block_size: int = 3) -> np.ndarray:
    """The smaller eigenvalue of the structure tensor at every pixel (the seed's corner response)."""
    _check_block(block_size)
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image: expected a 2-D grey image, got shape {img.shape}")
    return _min_eigenvalues(img[None], block_size, _scale(image, block_size))[0]


def local_maxima(response: np.ndarray, threshold: float, radius: int = 1) -> np.ndarray:
    """(k, 2) integer (u, v) of the pixels that are the maximum of their (2r+1)² neighbourhood and ≥ threshold."""
    r32 = np.asarray(response, dtype=np.float32)
    dil = cv2.dilate(r32, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    v, u = np.nonzero((r32 >= dil) & (r32 >= threshold))
    return np.column_stack([u, v])


class CornerDetector(Detector):
    """The marker's 4 outer corners by the structure tensor, tracked frame to frame (see the module)."""

    name = "corners"

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem)
        if problem.perception.pattern != "aruco" or self.n != 4:
            raise ProblemError(problem.source, "perception.detector",
                               "'corners' tracks a marker's 4 outer corners: it needs perception.pattern = 'aruco'")
        self.cells = int(_marker_cells(problem).shape[0])
        self.prev: np.ndarray | None = None
        self.motion: float | None = None  # how far the corners moved between the last two frames (px)
        self._finder: Any = None  # the ArUco detector of the full-frame fallback (made when first needed)
        self.full_detections = 0  # frames that fell back to a full detection

    def reset(self) -> None:
        super().reset()
        self.prev = None
        self.motion = None

    def _after(self, grey: np.ndarray, found: np.ndarray) -> None:
        self.prev = grey
        both = self.last is not None and np.isfinite(self.last).all() and np.isfinite(found).all()
        self.motion = float(np.max(np.linalg.norm(found - self.last, axis=1))) if both else None

    def _track_flat(self, grey: np.ndarray, pts: np.ndarray) -> np.ndarray | None:
        """Single-level Lucas-Kanade of ``pts`` from the last frame, each in its own tile; None if one is not
        tracked (or a tile leaves the image)."""
        if self.prev is None:
            return None
        half, reach = LK_TILE_HALF_PX, LK_TILE_HALF_PX - LK_WINDOW[0] // 2 - 1
        size = 2 * half + 1
        before, now, start, offset = [], [], [], []
        for k, (u, v) in enumerate(pts.tolist()):
            x0, y0 = round(u) - half, round(v) - half
            if x0 < 0 or y0 < 0 or x0 + size > self.width or y0 + size > self.height:
                return None
            before.append(self.prev[y0:y0 + size, x0:x0 + size])
            now.append(grey[y0:y0 + size, x0:x0 + size])
            start.append((u - x0 + k * size, v - y0))
            offset.append((x0 - k * size, y0))
        b, n = np.hstack(before), np.hstack(now)  # the tiles side by side
        p0 = np.array(start, dtype=np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(b, n, p0, None, winSize=LK_WINDOW, maxLevel=0, criteria=LK_CRITERIA)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(n, b, p1, None, winSize=LK_WINDOW, maxLevel=0, criteria=LK_CRITERIA)
        if not (st.all() and st2.all()):
            return None
        tracked = p1.reshape(-1, 2).tolist()
        for (u0, v0), (u1, v1), (ub, vb) in zip(p0.reshape(-1, 2).tolist(), tracked, back.reshape(-1, 2).tolist(),
                                                  strict=True):
            if not (max(abs(u1 - u0), abs(v1 - v0)) <= reach and math.hypot(ub - u0, vb - v0) <= LK_BACKTRACK_PX):
                return None  # (a NaN fails too)
        return np.array(tracked) + np.array(offset)

    def _guesses(self, grey: np.ndarray, predicted: np.ndarray | None) -> np.ndarray:
        if predicted is not None or self.prev is None or self.last is None:
            return super()._guesses(grey, predicted)
        guesses = np.full((self.n, 2), np.nan)
        ok = np.flatnonzero(np.all(np.isfinite(self.last), axis=1))
        if ok.size == 0:
            return self.reference.copy()
        pts = self.last[ok]
        if self.motion is not None and self.motion <= LK_FLAT_MOTION * (LK_WINDOW[0] // 2):
            tracked = self._track_flat(grey, pts)
            if tracked is not None:
                guesses[ok] = tracked
                return guesses
        # Both frames cropped around the last corners (the crop's corner on the coarsest level's grid, so
        # the pyramids are the full frames' near the corners).
        step = 2 ** LK_LEVELS
        x0, y0 = (max(0, int(v - LK_MARGIN_PX) // step * step) for v in pts.min(axis=0))
        x1, y1 = min(self.width, int(pts[:, 0].max() + LK_MARGIN_PX) + 1), min(self.height,
                                                                              int(pts[:, 1].max() + LK_MARGIN_PX) + 1)
        shift = np.array([x0, y0], dtype=np.float32)
        p0 = (pts.astype(np.float32) - shift).reshape(-1, 1, 2)
        before, now = self.prev[y0:y1, x0:x1], grey[y0:y1, x0:x1]
        p1, st, _ = cv2.calcOpticalFlowPyrLK(before, now, p0, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS,
                                             criteria=LK_CRITERIA)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(now, before, p1, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS,
                                                criteria=LK_CRITERIA)
        good = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
                                                         <= LK_BACKTRACK_PX)
        guesses[ok[good]] = p1.reshape(-1, 2)[good] + shift
        return guesses

    def _cell_px(self, guesses: np.ndarray) -> float:
        g = guesses.tolist()
        if not all(math.isfinite(v) for p in g for v in p):
            g = self.reference.tolist()
        return max(min(cell_widths(g, self.cells)), 2.0)

    def _detect(self, grey: np.ndarray, guesses: np.ndarray) -> np.ndarray:
        """The corners near ``guesses``; when they fail the motion model (a corner lost, or the four not
        moved as one plane: see :func:`motion_residual_px`) after a jump, those of a full detection."""
        out = self._detect_near(grey, guesses)
        if np.isfinite(out).all() and (self.last is None or not np.isfinite(self.last).all()
                                       or motion_residual_px(self.last, out) <= JUMP_RESIDUAL_PX):
            return out
        found = self._full_detection(grey, guesses)
        if found is None:
            return out
        fresh = self._detect_near(grey, found)
        if np.isfinite(fresh).sum() > np.isfinite(out).sum() or (
                np.isfinite(fresh).all() and np.max(np.linalg.norm(fresh - found, axis=1)) <= FULL_AGREE_PX):
            return fresh
        return out

    def _full_detection(self, grey: np.ndarray, near: np.ndarray) -> np.ndarray | None:
        """The marker's corners found in the whole frame by OpenCV's ArUco detection (pixel level)."""
        if self._finder is None:
            from .detectors import ArucoMarkerDetector

            self._finder = ArucoMarkerDetector(self.problem)
        self.full_detections += 1
        return self._finder._find(grey, (0, 0, self.width, self.height), near)

    def _detect_near(self, grey: np.ndarray, guesses: np.ndarray) -> np.ndarray:
        cell = self._cell_px(guesses)
        window, zero = windows_for(cell, self.blur_px)
        radius = min(max(round(0.5 * cell), 2), 10)
        block = 3 if cell < 10 else 5
        pad = radius + block // 2 + 2
        g = guesses.tolist()
        usable = self._inside(guesses, window + 2).tolist()
        boxes: dict[int, tuple[int, int, int, int]] = {}
        for k, (gu, gv) in enumerate(g):
            if usable[k]:
                boxes[k] = (max(0, int(gu) - pad), max(0, int(gv) - pad),
                            min(self.width, int(gu) + pad + 2), min(self.height, int(gv) + pad + 2))
        # the patches' responses and their peaks, those of one size at once
        by_shape: dict[tuple[int, int], list[int]] = {}
        for i, (x0, y0, x1, y1) in boxes.items():
            by_shape.setdefault((y1 - y0, x1 - x0), []).append(i)
        found = np.full((len(g), 2), np.nan)
        e = block // 2 + 1  # no peaks this near a patch's edge
        for idx in by_shape.values():
            stack = np.stack([grey[boxes[i][1]:boxes[i][3], boxes[i][0]:boxes[i][2]] for i in idx])
            near = np.array([(g[i][0] - boxes[i][0], g[i][1] - boxes[i][1]) for i in idx], dtype=np.float64)
            peaks = np.empty((len(idx), 2))
            _nearest_peaks(stack, block, _scale(grey, block), e, QUALITY, MIN_RESPONSE, near, float(radius), peaks)
            for n, i in enumerate(idx):
                found[i] = peaks[n] + (boxes[i][0], boxes[i][1])
        out, _ = subpix(grey, found, window, zero)
        for i, (u, v) in enumerate(out.tolist()):
            du, dv = u - g[i][0], v - g[i][1]
            if not math.sqrt(du * du + dv * dv) <= radius + 1.0:
                out[i] = math.nan
        if np.isfinite(out).all():
            out = refine_marker(grey, out, self, self.cells, corner_subpix=False)
        out[~self._inside(out, BORDER_PX)] = np.nan
        return out
