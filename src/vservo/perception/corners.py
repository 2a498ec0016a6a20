"""The seed's corner detector (§11.3), written out: the structure tensor and its smaller eigenvalue.

At each pixel, M = Σ_window [[I_u², I_u I_v], [I_u I_v, I_v²]] sums the image gradient's outer
product over a window; a corner is where both eigenvalues of M are large, i.e. where the smaller
one, λ_min = (a + c)/2 − √(((a − c)/2)² + b²), is (the Shi–Tomasi response). The gradient is the 3×3
Sobel operator and the window a box, scaled as OpenCV's ``cornerMinEigenVal`` scales them so the
two responses can be compared (tests/test_perception_corners.py).

``CornerDetector`` finds the 4 outer corners of the target's marker: it tracks last frame's corners
into the new frame with pyramidal Lucas–Kanade (``cv2.calcOpticalFlowPyrLK``, checked forwards and
backwards), takes the non-maximum-suppressed λ_min peak nearest each prediction, refines it with
``cv2.cornerSubPix`` and, when all four are found, fits the marker's sides (``refine.refine_quad``).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import ProblemError
from ..problem import Problem
from .detectors import BORDER_PX, Detector, refine_marker
from .patterns import _marker_cells
from .refine import border_widths, subpix, windows_for

QUALITY = 0.1  # a peak must reach this fraction of the strongest response near the prediction
MIN_RESPONSE = 1e-4  # ... and this absolute λ_min (image in [0, 1], OpenCV's scaling)
LK_WINDOW = (15, 15)  # pyramidal Lucas-Kanade: window, pyramid levels, stopping rule
LK_LEVELS = 2
LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
LK_BACKTRACK_PX = 0.5  # forward-backward tracking must return within this of where it started


def _reflect_pad(a: np.ndarray, r: int) -> np.ndarray:
    """Pad by r pixels, mirrored without repeating the edge (numpy's "reflect", OpenCV's BORDER_REFLECT_101)."""
    if min(a.shape) <= r:
        return np.pad(a, r, mode="reflect")
    return cv2.copyMakeBorder(a, r, r, r, r, cv2.BORDER_REFLECT_101)


def _box_sum(a: np.ndarray, block: int) -> np.ndarray:
    """Sum over a block×block window centred on each pixel (reflected borders), by an integral image."""
    r = block // 2
    p = _reflect_pad(a, r)
    s = np.zeros((p.shape[0] + 1, p.shape[1] + 1))
    s[1:, 1:] = p.cumsum(axis=0).cumsum(axis=1)
    h, w = a.shape
    return s[block:block + h, block:block + w] - s[:h, block:block + w] - s[block:block + h, :w] + s[:h, :w]


def structure_tensor(image: np.ndarray, block_size: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Σ I_u², Σ I_u I_v, Σ I_v²) over a ``block_size`` window at every pixel of a grey image.

    Gradients by the 3×3 Sobel operator on the image scaled to [0, 1] (uint8) and divided by
    4·block_size, as OpenCV's corner functions do.
    """
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size: expected an odd window size >= 1, got {block_size}")
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image: expected a 2-D grey image, got shape {img.shape}")
    scale = 1.0 / (4.0 * block_size * (255.0 if np.asarray(image).dtype == np.uint8 else 1.0))
    p = _reflect_pad(img, 1)
    du = p[:, 2:] - p[:, :-2]  # horizontal difference, then vertical [1, 2, 1] smoothing
    iu = (du[:-2] + 2.0 * du[1:-1] + du[2:]) * scale
    dv = p[2:, :] - p[:-2, :]
    iv = (dv[:, :-2] + 2.0 * dv[:, 1:-1] + dv[:, 2:]) * scale
    return _box_sum(iu * iu, block_size), _box_sum(iu * iv, block_size), _box_sum(iv * iv, block_size)


def min_eigenvalue(image: np.ndarray, block_size: int = 3) -> np.ndarray:
    """The smaller eigenvalue of the structure tensor at every pixel (the seed's corner response)."""
    a, b, c = structure_tensor(image, block_size)
    half = 0.5 * (a - c)
    return 0.5 * (a + c) - np.sqrt(half * half + b * b)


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

    def reset(self) -> None:
        super().reset()
        self.prev = None

    def _after(self, grey: np.ndarray, found: np.ndarray) -> None:
        self.prev = grey

    def _guesses(self, grey: np.ndarray, predicted: np.ndarray | None) -> np.ndarray:
        if predicted is not None or self.prev is None or self.last is None:
            return super()._guesses(grey, predicted)
        guesses = np.full((self.n, 2), np.nan)
        ok = np.flatnonzero(np.all(np.isfinite(self.last), axis=1))
        if ok.size == 0:
            return self.reference.copy()
        p0 = self.last[ok].astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, grey, p0, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS,
                                             criteria=LK_CRITERIA)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(grey, self.prev, p1, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS,
                                                criteria=LK_CRITERIA)
        good = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
                                                         <= LK_BACKTRACK_PX)
        guesses[ok[good]] = p1.reshape(-1, 2)[good]
        return guesses

    def _cell_px(self, guesses: np.ndarray) -> float:
        ref = guesses if np.isfinite(guesses).all() else self.reference
        return max(float(np.min(border_widths(ref, self.cells))), 2.0)

    def _detect(self, grey: np.ndarray, guesses: np.ndarray) -> np.ndarray:
        out = np.full((self.n, 2), np.nan)
        cell = self._cell_px(guesses)
        window, zero = windows_for(cell, self.blur_px)
        radius = int(np.clip(round(0.5 * cell), 2, 10))
        block = 3 if cell < 10 else 5
        pad = radius + block // 2 + 2
        usable = self._inside(guesses, window + 2)
        for i in np.flatnonzero(usable):
            gu, gv = guesses[i]
            x0, y0 = max(0, int(gu) - pad), max(0, int(gv) - pad)
            x1, y1 = min(self.width, int(gu) + pad + 2), min(self.height, int(gv) + pad + 2)
            resp = min_eigenvalue(grey[y0:y1, x0:x1], block)
            inner = np.zeros_like(resp, dtype=bool)
            inner[block // 2 + 1:-(block // 2 + 1), block // 2 + 1:-(block // 2 + 1)] = True  # no patch-edge peaks
            peaks = local_maxima(np.where(inner, resp, 0.0), max(MIN_RESPONSE, QUALITY * float(resp.max())))
            if len(peaks) == 0:
                continue
            uv = peaks + np.array([x0, y0])
            d = np.linalg.norm(uv - guesses[i], axis=1)
            j = int(np.argmin(d))
            if d[j] <= radius:
                out[i] = uv[j]
        out, _ = subpix(grey, out, window, zero)
        moved = np.linalg.norm(out - guesses, axis=1)
        out[~(moved <= radius + 1.0)] = np.nan
        if np.isfinite(out).all():
            out = refine_marker(grey, out, self, self.cells, corner_subpix=False)
        out[~self._inside(out, BORDER_PX)] = np.nan
        return out
