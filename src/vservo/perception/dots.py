"""The ``dots`` detector: dark discs on a light ground, their grey-level weighted centroids.

Near the predictions the detector takes the grey levels' 1st and 99th percentiles, thresholds
halfway, and finds the dark pixels' 8-connected components from their outer boundaries
(``cv2.findContours``: it reads a large dark region's border, not all of it). A component counts as a
dot when its area is within [0.3, 3]× the disc's expected area and neither the search region nor
the image's border cuts it. Its centroid weighs each pixel by how dark it is, up to the contrast,
over the component dilated by 2 pixels (the blurred rim included): one compiled pass per component
(``_dot_centroid``, a flood fill in the component's box). Dots are matched one to one to the
nearest predictions (``_match_nearest``).
"""

from __future__ import annotations

import math
import statistics

import cv2
import numpy as np

from ..errors import ProblemError
from ..problem import Problem
from .compiled import compiled
from .detectors import BORDER_PX, Detector
from .patterns import planar_target

DILATE_PX = 2  # the centroid's mask reaches this far (Chebyshev) around the component


@compiled()
def _percentiles_u8(values: np.ndarray, qs: np.ndarray) -> np.ndarray:
    """``np.percentile(values, qs)`` (linear interpolation) of 8-bit values (2-D, any strides), from their histogram."""
    hist = np.zeros(256, np.int64)
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            hist[values[i, j]] += 1
    cum = np.cumsum(hist)
    n = cum[-1]
    out = np.empty(len(qs))
    for k in range(len(qs)):
        pos = qs[k] / 100.0 * (n - 1)
        i = math.floor(pos)
        lo = np.searchsorted(cum, i, side="right")  # the i-th and the next order statistics
        hi = np.searchsorted(cum, min(i + 1, n - 1), side="right")
        out[k] = float(lo) + (pos - i) * float(hi - lo)
    return out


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


@compiled()
def _dot_centroid(patch: np.ndarray, dark_max: int, weight: np.ndarray, u: int, v: int, x: int, y: int, w: int,
                  h: int, area_lo: float, area_hi: float) -> tuple[float, float]:
    """The weighted centroid (patch pixels) of the 8-connected component of pixels ≤ ``dark_max`` that holds
    (``u``, ``v``) and lies in its box ``x, y, w, h``; NaN if its area is outside [``area_lo``, ``area_hi``].

    Each pixel within DILATE_PX of the component (in the patch) weighs ``weight[grey level]``.
    """
    ph, pw = patch.shape
    seen = np.zeros((h, w), np.bool_)
    todo = np.empty(w * h, np.int64)  # the component, as flat indices into its box
    seen[v - y, u - x] = True
    todo[0] = (v - y) * w + (u - x)
    size, head = 1, 0
    while head < size:  # flood fill (8-connected), inside the box
        r, c = todo[head] // w, todo[head] % w
        head += 1
        for rr in range(max(r - 1, 0), min(r + 2, h)):
            for cc in range(max(c - 1, 0), min(c + 2, w)):
                if not seen[rr, cc] and patch[y + rr, x + cc] <= dark_max:
                    seen[rr, cc] = True
                    todo[size] = rr * w + cc
                    size += 1
    if not area_lo <= size <= area_hi:
        return math.nan, math.nan  # too small or large for a dot
    d = DILATE_PX
    r0, c0 = max(y - d, 0), max(x - d, 0)  # the box grown by d, in the patch
    r1, c1 = min(y + h + d, ph), min(x + w + d, pw)
    mask = np.zeros((r1 - r0, c1 - c0), np.bool_)
    for k in range(size):
        r, c = y + todo[k] // w, x + todo[k] % w
        for rr in range(max(r - d, r0), min(r + d + 1, r1)):
            for cc in range(max(c - d, c0), min(c + d + 1, c1)):
                mask[rr - r0, cc - c0] = True
    total = su = sv = 0.0
    for rr in range(r0, r1):
        for cc in range(c0, c1):
            if mask[rr - r0, cc - c0]:
                g = weight[patch[rr, cc]]
                total += g
                su += g * cc
                sv += g * rr
    if not total > 0.0:
        return math.nan, math.nan
    return su / total, sv / total


def _dot_candidates(patch: np.ndarray, dark_max: int, weight: np.ndarray, area_lo: float, area_hi: float,
                    x0: int, y0: int, width: int, height: int, border: int) -> list[tuple[float, float]]:
    """Image pixels of the dots in ``patch`` (the image from pixel (``x0``, ``y0``)), in the order of their
    first pixels, row by row.

    Dark pixels are those ≤ ``dark_max``. A dot is an 8-connected component of them whose box holds
    at least ``area_lo`` pixels and whose area is within [``area_lo``, ``area_hi``], with its box off
    the patch's edge and ``border`` px inside the ``width`` × ``height`` image.
    """
    _, dark = cv2.threshold(patch, dark_max, 1, cv2.THRESH_BINARY_INV)
    ph, pw = patch.shape
    out = []
    for x, y, w, h, (u, v) in _components(dark, area_lo):
        if x == 0 or y == 0 or x + w >= pw or y + h >= ph:
            continue  # not a whole dot: cut by the search region
        if x0 + x < border or y0 + y < border or x0 + x + w > width - border or y0 + y + h > height - border:
            continue  # cut by the image border: its centroid would be biased
        cu, cv = _dot_centroid(patch, dark_max, weight, u, v, x, y, w, h, area_lo, area_hi)
        if math.isfinite(cu):
            out.append((cu + x0, cv + y0))
    return out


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
        lo, hi = _percentiles_u8(patch[::2, ::2], _PERCENTILES).tolist()
        if hi - lo < 20.0:
            return out
        # dark pixels: grey < the halfway level (for 8-bit values, <= its ceiling - 1)
        dark_max = math.ceil(0.5 * (lo + hi)) - 1
        weight = np.clip(hi - np.arange(256.0), 0.0, hi - lo)  # of each grey level: how dark, up to the contrast
        area = math.pi * r_px * r_px
        cands = _dot_candidates(patch, dark_max, weight, 0.3 * area, 3.0 * area, x0, y0, self.width, self.height,
                                BORDER_PX)
        if not cands:
            return out
        return _match_nearest(guesses, cands, usable, _gate(guesses, usable))


_PERCENTILES = np.array([1.0, 99.0])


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
