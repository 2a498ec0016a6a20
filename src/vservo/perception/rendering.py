"""The 8-bit grey image the true camera sees of a planar target (DESIGN §3c).

Exact for planar targets: every image pixel looks up the pattern through the plane-to-image
homography, after the true lens's distortion (k1 k2 p1 p2 k3, OpenCV's model) has been undone for
that pixel by a map computed once per camera. Only the region the target covers is drawn; the rest
of the frame is a uniform background. Then, in this order: motion blur (the average of the images
seen from the poses the camera passes through during the exposure, centred on the frame's instant),
defocus blur (Gaussian, sigma ``blur_px``), sensor noise (Gaussian, sigma ``image_noise`` grey
levels; fresh per frame, or a window of a per-run ``noise.NoiseBank``) and rounding to 8 bits.

The pattern is sampled from a box-filtered texture whose texels project to between 0.7 and 1
subpixel (1/``supersample`` px) where the target is nearest to the camera (textures are cached by
resolution), so edges are anti-aliased and sit where the geometry puts them. Per frame: an 8-bit
bilinear pass (the texture warped into a persistent canvas of the ideal image, then through the
lens map) gives every pixel whose 3×3 neighbourhood is flat its exact level (the pattern's levels
are whole grey levels); the pixels an edge crosses are then averaged over their area from s²
samples of the float texture.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict

import cv2
import numpy as np
import pinocchio as pin

from ..problem import Problem
from .lens import distort_normalised, distort_pixels
from .noise import NoiseBank
from .outline import SIDE_PIECES, pattern_outline
from .patterns import PlanarTarget, draw_texture, planar_target

BLACK_LEVEL = 30.0  # grey level of the pattern's black parts
WHITE_LEVEL = 220.0  # ... of its white parts (below 255, so noise is not clipped)
BACKGROUND_LEVEL = 110.0  # everything that is not the target's plane
MIN_DEPTH_M = 1e-3  # a pattern corner nearer than this (or behind) switches to the per-pixel ray test
MAX_TEXELS = 8192  # cap on a texture's side
MAX_EXPOSURE_SAMPLES = 16  # poses averaged over an exposure, at most
UNDISTORT_TOLERANCE_PX = 0.01  # pixels whose undistortion does not converge this well show background
SUPERSAMPLE = 2  # each edge pixel averages SUPERSAMPLE² samples of the pattern (its area, as a sensor's pixel does)
_NOWHERE = -2.0e4  # ideal coordinate of the pixels the lens model cannot undo (fits cv2's int16 maps)
# Pixels within BAND_PX // 2 of the pixels the pattern's drawn outline passes through (a disc) are averaged
# over their area: a pixel's samples and their bilinear texels reach about 1.1 px from its centre.
BAND_PX = 3
_SHIFT = 4  # fractional bits of the outline's vertices when drawn
_MAX_DRAWN_PX = 1.0e6  # outline vertices farther than this from the region are left to the image path
OUTLINE_FOLD_FRACTION = 0.8  # the fast path maps outline vertices through the lens up to this fraction of its fold's r²
_REMAP_COLS = 32000  # columns of a map cv2.remap takes at once (it needs fewer than 2^15)
_COARSE = 8  # step of the coarse grid used to find the region a distorted target covers


def _axis_aligned(pts: np.ndarray) -> bool:
    """Whether 4 corners (TL, TR, BR, BL) form a rectangle aligned with the plane's axes (to 1e-6 of a side)."""
    tl, tr, br, bl = pts
    side = float(np.linalg.norm(tr - tl))
    return bool(abs(tl[1] - tr[1]) + abs(bl[1] - br[1]) + abs(tl[0] - bl[0]) + abs(tr[0] - br[0]) < 1e-6 * side)


def _apply(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """A 3×3 projective map applied to (n, 2) points."""
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    return p[:, :2] / p[:, 2:3]


@dataclasses.dataclass(frozen=True)
class _Texture:
    """One resolution of the pattern: grey levels (float32 and rounded to 8 bits), its texel -> plane map,
    its texels per metre, the outline's vertices and whether it is fine enough for the view."""

    grey: np.ndarray
    grey_u8: np.ndarray
    texel_to_plane: np.ndarray
    ppm: float
    outline: np.ndarray  # (P, 2) the texture's rectangle, then the black loops, on the drawn target's plane
    fine: bool = True


def _inverse3(H: np.ndarray) -> np.ndarray:
    """The inverse of a 3×3 projective map up to scale (its adjugate), scaled to a largest entry of 1."""
    (a, b, c), (d, e, f), (g, h, i) = H.tolist()
    adj = np.array([[e * i - f * h, c * h - b * i, b * f - c * e], [f * g - d * i, a * i - c * g, c * d - a * f],
                    [d * h - e * g, b * g - a * h, a * e - b * d]])
    return adj / np.abs(adj).max()


def _radial_fold_r2(dist: np.ndarray) -> float:
    """The smallest r² > 0 where the radial map r (1 + k1 r² + k2 r⁴ + k3 r⁶) stops increasing (inf: never)."""
    k1, k2, k3 = float(dist[0]), float(dist[1]), float(dist[4])
    roots = np.roots([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0]) if (k1, k2, k3) != (0.0, 0.0, 0.0) else np.zeros(0)
    real = [float(u.real) for u in np.atleast_1d(roots) if abs(u.imag) < 1e-12 and u.real > 0.0]
    return min(real) if real else math.inf


def _se3_exp(oMc: pin.SE3, twist: np.ndarray, tau: float) -> pin.SE3:
    return oMc * pin.exp6(pin.Motion(np.asarray(twist, dtype=float) * tau))


class Renderer:
    """Draws the true camera's images of one problem's planar target; reuse it across frames.

    Raises ProblemError (exit 2) for a target that is not planar or a pattern that does not fit it.
    """

    def __init__(self, problem: Problem, supersample: int = SUPERSAMPLE) -> None:
        self.problem = problem
        self.supersample = int(supersample)
        self.camera = problem.camera
        self.settings = problem.perception
        self.target: PlanarTarget = planar_target(problem)
        self.K = self.camera.K
        self.dist = np.asarray(self.settings.distortion, dtype=float)
        self.distorted = bool(np.any(self.dist != 0.0))
        self.width, self.height = int(self.camera.width), int(self.camera.height)
        self._base_ppm = 1024.0 / max(self.target.extent_m)
        self._textures: dict[int, _Texture] = {}
        self._background = np.full((self.height, self.width), BACKGROUND_LEVEL, np.float32)
        self._noise = np.empty((self.height, self.width), np.float32)
        off = (np.arange(self.supersample, dtype=np.float64) + 0.5) / self.supersample - 0.5
        offsets = np.stack(np.meshgrid(off, off), axis=-1).reshape(-1, 2)  # subpixel offsets (s², 2)
        # each subpixel sample k as a linear map of (x, y, 1) ...
        self._plain_rows = np.array([[[1.0, 0.0, ou], [0.0, 1.0, ov], [0.0, 0.0, 1.0]] for ou, ov in offsets])
        # ... or of a lens row (x, y, dx/du, dx/dv, dy/du, dy/dv, 1): the lens map linearised over the pixel
        self._lens_rows = np.array([[[1.0, 0.0, ou, ov, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, ou, ov, 0.0],
                                     [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]] for ou, ov in offsets])
        self._kernel = np.ones((3, 3), np.uint8)
        self._band_kernel = np.ones((BAND_PX, BAND_PX), np.uint8)
        self._undistorted: np.ndarray | None = None  # (H, W, 2) ideal pixel of each image pixel
        self._fixed: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))  # into the canvas, fixed point
        self._lens = np.zeros((0, 7), np.float32)  # per pixel (row-major): ideal x, y, derivatives, 1
        self._canvas = np.zeros((0, 0), np.uint8)  # the ideal image's reachable range; background outside the box
        self._canvas_origin = (0, 0)
        self._last_view: tuple[np.ndarray, pin.SE3, np.ndarray] | None = None
        self._fixed_image: tuple[np.ndarray, np.ndarray] | None = None  # apply_camera's lens map
        self._coarse: np.ndarray | None = None
        self._bad: np.ndarray | None = None  # (H, W) pixels whose undistortion does not converge, if any
        self._r2_seen = -1.0  # largest normalised r² of an ideal point some pixel sees
        self._r2_outline = -1.0  # ... of an outline vertex the fast path maps through the lens
        self._ideal_range: tuple[np.ndarray, np.ndarray] | None = None
        w, h = self.target.extent_m
        s = np.linspace(-0.5, 0.5, 9)
        edge = np.concatenate([np.column_stack([s, np.full(9, -0.5)]), np.column_stack([np.full(9, 0.5), s]),
                               np.column_stack([-s, np.full(9, 0.5)]), np.column_stack([np.full(9, -0.5), -s])])
        self._outline_p = edge * np.array([w, h])  # samples of the pattern's outline on the plane, m
        # A marker whose corners are not an axis-aligned square on the plane (a slightly skewed target):
        # draw the exact square marker and map it onto the plane by the homography that puts its
        # corners on the points, instead of resampling a warped marker into the texture.
        self._drawn: PlanarTarget = self.target
        self._to_plane: np.ndarray = np.eye(3)  # drawn target's plane -> the target's plane (homogeneous)
        pts = self.target.points_p
        if self.target.kind == "aruco" and not _axis_aligned(pts):
            side = float(np.mean(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)))
            square = 0.5 * side * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
            grow = side / (np.max(pts, axis=0) - np.min(pts, axis=0))
            extent = (float(self.target.extent_m[0] * grow[0]), float(self.target.extent_m[1] * grow[1]))
            self._drawn = dataclasses.replace(self.target, points_p=square, extent_m=extent)
            self._to_plane = cv2.getPerspectiveTransform(square.astype(np.float32), pts.astype(np.float32))
            self._outline_p = _apply(self._to_plane, edge * np.array(extent))
        self._outline = pattern_outline(self._drawn)
        sizes = [4 * 4 * SIDE_PIECES] + [len(loop) for loop in self._outline.black]  # the rectangle first
        self._loop_splits = np.cumsum(sizes)[:-1]

    # --- geometry ---------------------------------------------------------------------------------
    def _cMp(self, oMc: pin.SE3) -> pin.SE3:
        return self._view(oMc)[0]

    def _view(self, oMc: pin.SE3) -> tuple[pin.SE3, np.ndarray]:
        """The plane's pose in the camera at ``oMc`` and the pattern's outline samples there (36, 3).

        Remembered for the last pose (one frame asks for them several times)."""
        key = oMc.homogeneous
        if self._last_view is None or not np.array_equal(self._last_view[0], key):
            cMp = oMc.actInv(self.target.oMp)
            self._last_view = (key.copy(), cMp, self._outline_p @ cMp.rotation[:, :2].T + cMp.translation)
        return self._last_view[1], self._last_view[2]

    def _texture(self, cMp: pin.SE3) -> _Texture:
        """The cached texture fine enough for this view (one texel per subpixel where the target is
        nearest, unless ``MAX_TEXELS`` caps it)."""
        z = (self._outline_p[::9] @ cMp.rotation[:, :2].T + cMp.translation)[:, 2]
        z_near = max(float(np.min(z)), MIN_DEPTH_M)
        needed = self.supersample * max(self.camera.fx, self.camera.fy) / z_near  # one texel per subpixel
        level = math.ceil(2.0 * math.log2(needed / self._base_ppm) - 1e-9)
        level = min(level, math.floor(2.0 * math.log2(MAX_TEXELS / max(self.target.extent_m) / self._base_ppm)))
        if level not in self._textures:
            ppm = self._base_ppm * 2.0 ** (level / 2.0)
            tex = BLACK_LEVEL + (WHITE_LEVEL - BLACK_LEVEL) / 255.0 * draw_texture(self._drawn, ppm)
            self._textures[level] = _Texture(tex.astype(np.float32), np.clip(np.rint(tex), 0, 255).astype(np.uint8),
                                             self._to_plane @ self._drawn.texel_to_plane(ppm), ppm,
                                             np.vstack([self._outline.rectangle(self._drawn.size_m(ppm)),
                                                        *self._outline.black]))
        texture = self._textures[level]
        return texture if texture.ppm >= needed * (1.0 - 1e-9) else dataclasses.replace(texture, fine=False)

    def homography(self, oMc: pin.SE3, texel_to_plane: np.ndarray | None = None) -> np.ndarray:
        """3×3 map from plane (x, y) in m (or texels, given their map to the plane) to ideal pixels at ``oMc``."""
        cMp = self._cMp(oMc)
        Hp = self.K @ np.column_stack([cMp.rotation[:, 0], cMp.rotation[:, 1], cMp.translation])
        return Hp if texel_to_plane is None else Hp @ texel_to_plane

    def undistorted_grid(self) -> np.ndarray:
        """(H, W, 2) float32: for every pixel of the true (distorted) image, the ideal pinhole pixel it sees."""
        if self._undistorted is None:
            vv, uu = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
            uv = np.column_stack([uu.ravel(), vv.ravel()])
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
            ideal = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, R=None, P=self.K,
                                        criteria=crit).reshape(-1, 2)
            back = self.camera.to_pixels(distort_normalised(self.camera.to_normalised(ideal), self.dist))
            bad = ~(np.linalg.norm(back - uv, axis=1) <= UNDISTORT_TOLERANCE_PX)
            ideal[bad] = _NOWHERE  # never inside a pattern: these pixels show background
            grid = ideal.reshape(self.height, self.width, 2).astype(np.float32)
            self._undistorted = grid
            self._bad = bad.reshape(self.height, self.width) if bad.any() else None
            valid = ideal[~bad]
            self._ideal_range = (valid.min(axis=0), valid.max(axis=0)) if valid.size else (np.zeros(2), -np.ones(2))
            seen = self.camera.to_normalised(valid)
            self._r2_seen = float(np.max(np.sum(seen * seen, axis=1))) if valid.size else -1.0
            self._r2_outline = max(self._r2_seen, OUTLINE_FOLD_FRACTION * _radial_fold_r2(self.dist))
            # The canvas holds the ideal image over every ideal pixel the camera sees (each frame draws
            # the pattern's box into it); the lens map into it in fixed point, converted once.
            lo, hi = self._ideal_range
            ox, oy = math.floor(lo[0]) - 4, math.floor(lo[1]) - 4
            cw, ch = max(1, math.ceil(hi[0]) + 6 - ox), max(1, math.ceil(hi[1]) + 6 - oy)
            self._canvas = np.full((ch, cw), round(BACKGROUND_LEVEL), np.uint8)
            self._canvas_origin = (ox, oy)
            self._fixed = cv2.convertMaps(grid[..., 0] - np.float32(ox), grid[..., 1] - np.float32(oy), cv2.CV_16SC2)
            # the map's Jacobian, for the subpixel samples of edge pixels
            dx_dv, dx_du = np.gradient(grid[..., 0])
            dy_dv, dy_du = np.gradient(grid[..., 1])
            ones = np.ones_like(dx_du)
            lens = np.stack([grid[..., 0], grid[..., 1], dx_du, dx_dv, dy_du, dy_dv, ones], axis=-1)
            self._lens = np.ascontiguousarray(lens.reshape(-1, 7), dtype=np.float32)
            self._coarse = self._undistorted[::_COARSE, ::_COARSE]
        return self._undistorted

    def distort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels (n, 2) -> where the true lens puts them in the image."""
        return distort_pixels(uv, self.camera, tuple(self.dist))

    def _region(self, oMc: pin.SE3) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) of the image the pattern can cover at ``oMc`` (padded), None if off-image."""
        pc = self._view(oMc)[1]
        if np.any(pc[:, 2] <= MIN_DEPTH_M):
            if np.all(pc[:, 2] <= MIN_DEPTH_M):
                return None
            return (0, 0, self.width, self.height)
        xy = pc[:, :2] / pc[:, 2:3]
        uv = self.camera.to_pixels(xy)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        if self.distorted:
            self.undistorted_grid()
            assert self._coarse is not None
            if float(np.max(np.sum(xy * xy, axis=1))) <= self._r2_seen:
                # the outline lies where the lens is undone for some pixel: the lens puts it here (its
                # sides bend by well under a pixel between the 9 samples a side; the pad covers that)
                uv = self.camera.to_pixels(distort_normalised(xy, self.dist))
                lo, hi = uv.min(axis=0), uv.max(axis=0)
            else:  # farther out the lens model may fold: the pixels whose ideal point is near the outline
                c = self._coarse
                g = _COARSE
                inside = ((c[..., 0] >= lo[0] - g) & (c[..., 0] <= hi[0] + g)
                          & (c[..., 1] >= lo[1] - g) & (c[..., 1] <= hi[1] + g))
                rows, cols = np.nonzero(inside)
                if rows.size == 0:
                    return None
                lo = np.array([cols.min() - 1, rows.min() - 1]) * _COARSE
                hi = np.array([cols.max() + 1, rows.max() + 1]) * _COARSE
        pad = 2 + math.ceil(3.0 * self.settings.blur_px)
        x0, y0 = max(0, math.floor(lo[0]) - pad), max(0, math.floor(lo[1]) - pad)
        x1, y1 = min(self.width, math.ceil(hi[0]) + pad + 1), min(self.height, math.ceil(hi[1]) + pad + 1)
        if x0 >= x1 or y0 >= y1:
            return None
        return (x0, y0, x1, y1)

    def _ideal_box(self, oMc: pin.SE3) -> tuple[int, int, int, int] | None:
        """The box of the ideal (undistorted) image that the pattern covers and the camera's pixels see."""
        self.undistorted_grid()
        assert self._ideal_range is not None
        pc = self._view(oMc)[1]
        uv = self.camera.to_pixels(pc[:, :2] / pc[:, 2:3])
        lo = np.maximum(self._ideal_range[0], uv.min(axis=0)) - 2.0
        hi = np.minimum(self._ideal_range[1], uv.max(axis=0)) + 2.0
        if np.any(lo >= hi):
            return None
        return (math.floor(lo[0]), math.floor(lo[1]), math.ceil(hi[0]) + 1, math.ceil(hi[1]) + 1)

    def _draw(self, oMc: pin.SE3, roi: tuple[int, int, int, int]) -> np.ndarray:
        """The sharp image of the pattern at ``oMc`` over ``roi`` (float32 grey levels).

        A pixel no edge of the pattern can touch has the pattern's exact level there (the pattern's
        levels are whole grey levels). A pixel an edge may cross gets the average of s² samples of
        the pattern over its area (s = ``supersample``; texels of at most 1/s px); with a lens, over
        the area of the ideal pixel it sees (the lens map linearised over the pixel). Which pixels
        are which comes from the pattern's outline drawn through the pose and the lens (fast), or,
        where that is not safe (the lens model may fold there, or the texture is capped coarser than
        a subpixel), from the flatness of each pixel's 3×3 neighbourhood in a bilinear image.
        """
        cMp, pc = self._view(oMc)
        texture = self._texture(cMp)
        H = self.homography(oMc, texture.texel_to_plane)
        if np.any(pc[::9, 2] <= MIN_DEPTH_M):
            return self._draw_through(H, texture.grey, roi)
        classified = self._classify_by_outline(cMp, texture, roi)
        if classified is None:
            classified = self._classify_by_image(oMc, H, texture, roi)
        sharp, band = classified
        self._sample_area(sharp, band, roi, H, texture.grey)
        return sharp

    def _classify_by_outline(self, cMp: pin.SE3, texture: _Texture, roi: tuple[int, int, int, int]
                             ) -> tuple[np.ndarray, np.ndarray] | None:
        """(levels, band) over ``roi`` from the pattern's loops drawn into the image, or None where that
        is not safe. Levels (float32): the exact level of every pixel away from the edges; band (uint8,
        nonzero at the pixels an edge may touch): within ``BAND_PX // 2`` (Chebyshev) of a loop's pixels."""
        if not texture.fine:
            return None
        x0, y0, x1, y1 = roi
        M = np.column_stack([cMp.rotation[:, 0], cMp.rotation[:, 1], cMp.translation]) @ self._to_plane
        hom = texture.outline @ M[:, :2].T + M[:, 2]
        if not np.all(hom[:, 2] > MIN_DEPTH_M):
            return None
        xy = hom[:, :2] / hom[:, 2:3]
        if self.distorted:
            self.undistorted_grid()
            if float(np.max(np.einsum("ij,ij->i", xy, xy))) > self._r2_outline:
                return None  # the lens model may fold there
            xy = distort_normalised(xy, self.dist)
        cam = self.camera
        uv = xy * np.array([cam.fx, cam.fy]) + np.array([cam.cx - x0, cam.cy - y0])
        if not np.all(np.abs(uv) < _MAX_DRAWN_PX):
            return None
        loops = np.split(np.rint(uv * (1 << _SHIFT)).astype(np.int32), self._loop_splits)
        size = (y1 - y0, x1 - x0)
        levels = np.full(size, round(BACKGROUND_LEVEL), np.uint8)
        cv2.fillPoly(levels, loops[:1], round(WHITE_LEVEL), cv2.LINE_8, _SHIFT)
        cv2.fillPoly(levels, loops[1:], round(BLACK_LEVEL), cv2.LINE_8, _SHIFT)  # even-odd: the black cells
        line = np.zeros(size, np.uint8)
        cv2.polylines(line, loops, True, 255, 1, cv2.LINE_8, _SHIFT)
        band = cv2.dilate(line, self._band_kernel)
        if self._bad is not None:  # pixels the lens model cannot undo show background, as in the image path
            bad = self._bad[y0:y1, x0:x1]
            levels[bad] = round(BACKGROUND_LEVEL)
            band[bad] = 0
        return levels.astype(np.float32), band

    def _classify_by_image(self, oMc: pin.SE3, H: np.ndarray, texture: _Texture, roi: tuple[int, int, int, int]
                           ) -> tuple[np.ndarray, np.ndarray]:
        """(levels, band) over ``roi`` from the bilinear 8-bit image: a pixel whose 3×3 neighbourhood
        is flat there has that level; the band marks the others."""
        x0, y0, x1, y1 = roi
        size = (x1 - x0, y1 - y0)
        bg = (BACKGROUND_LEVEL,) * 4
        if not self.distorted:
            shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
            coarse_u8 = cv2.warpPerspective(texture.grey_u8, shift @ H, size, flags=cv2.INTER_LINEAR,
                                            borderMode=cv2.BORDER_CONSTANT, borderValue=bg)
        else:
            box = self._ideal_box(oMc)
            if box is None:
                return np.full((size[1], size[0]), BACKGROUND_LEVEL, np.float32), np.zeros((size[1], size[0]), np.uint8)
            ox, oy = self._canvas_origin
            ch, cw = self._canvas.shape
            X0, Y0 = max(box[0] - ox, 0), max(box[1] - oy, 0)  # the box in the canvas
            X1, Y1 = min(box[2] - ox, cw), min(box[3] - oy, ch)
            if X0 >= X1 or Y0 >= Y1:
                return np.full((size[1], size[0]), BACKGROUND_LEVEL, np.float32), np.zeros((size[1], size[0]), np.uint8)
            view = self._canvas[Y0:Y1, X0:X1]
            shift = np.array([[1.0, 0.0, -X0 - ox], [0.0, 1.0, -Y0 - oy], [0.0, 0.0, 1.0]])
            cv2.warpPerspective(texture.grey_u8, shift @ H, (X1 - X0, Y1 - Y0), dst=view, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=bg)
            fixed, frac = self._fixed
            # the canvas's edge is background (its margin is never drawn): replicating it is the background,
            # and cv2.remap is faster so than with a constant border
            coarse_u8 = cv2.remap(self._canvas, fixed[y0:y1, x0:x1], frac[y0:y1, x0:x1], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)
            view[...] = round(BACKGROUND_LEVEL)  # the canvas is background outside the box again
        return coarse_u8.astype(np.float32), cv2.morphologyEx(coarse_u8, cv2.MORPH_GRADIENT, self._kernel)

    def _sample_area(self, sharp: np.ndarray, band: np.ndarray, roi: tuple[int, int, int, int], H: np.ndarray,
                     tex: np.ndarray) -> None:
        """Overwrite ``sharp`` (over ``roi``) with the area average of the pixels ``band`` marks (nonzero)."""
        found = cv2.findNonZero(band)
        if found is None:
            return
        found = np.asarray(found, dtype=np.intp).reshape(-1, 2)
        xs, ys = found[:, 0] + roi[0], found[:, 1] + roi[1]
        Hinv = _inverse3(H)  # (a projective map: any scale; one with entries up to 1 suits float32)
        if self.distorted:  # per pixel (x, y, derivatives, 1) of the lens map
            rows = self._lens.take(ys * self.width + xs, axis=0)
            maps = Hinv @ self._lens_rows  # (s², 3, 7): sample k's homogeneous texel coordinates
        else:
            rows = np.column_stack([xs, ys, np.ones(len(xs))]).astype(np.float32)
            maps = Hinv @ self._plain_rows  # (s², 3, 3)
        s2 = len(maps)
        # (s², 3, N); a contiguous right operand keeps OpenBLAS on one thread (threads cost more here)
        h = (maps.reshape(3 * s2, -1).astype(np.float32) @ np.ascontiguousarray(rows.T)).reshape(s2, 3, -1)
        tx, ty = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]  # (s², N) texel coordinates of the samples
        bg = (BACKGROUND_LEVEL,) * 4
        vals = np.concatenate([  # cv2.remap takes maps of fewer than 2^15 columns
            cv2.remap(tex, tx[:, i:i + _REMAP_COLS], ty[:, i:i + _REMAP_COLS], cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=bg) for i in range(0, tx.shape[1], _REMAP_COLS)],
            axis=1)
        sharp.reshape(-1)[found[:, 1] * sharp.shape[1] + found[:, 0]] = vals.sum(axis=0) * np.float32(1.0 / s2)

    def _draw_through(self, H: np.ndarray, tex: np.ndarray, roi: tuple[int, int, int, int]) -> np.ndarray:
        """``_draw`` when the target's plane passes behind the camera: per-subpixel rays, those meeting
        the plane behind the camera see background."""
        x0, y0, x1, y1 = roi
        s = self.supersample
        size = (x1 - x0, y1 - y0)
        big = (size[0] * s, size[1] * s)
        if self.distorted:
            ideal = cv2.resize(self.undistorted_grid()[y0:y1, x0:x1], big, interpolation=cv2.INTER_LINEAR)
        else:
            vv, uu = np.mgrid[0:big[1], 0:big[0]].astype(np.float32)
            ideal = np.dstack([(uu + 0.5) / s - 0.5 + x0, (vv + 0.5) / s - 0.5 + y0]).astype(np.float32)
        Hinv = np.linalg.inv(H)
        maps = cv2.perspectiveTransform(np.ascontiguousarray(ideal), Hinv)
        w = Hinv[2, 0] * ideal[..., 0] + Hinv[2, 1] * ideal[..., 1] + Hinv[2, 2]
        maps[w <= 0] = _NOWHERE
        fine = cv2.remap(tex, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(BACKGROUND_LEVEL,) * 4)
        return np.asarray(cv2.resize(fine, size, interpolation=cv2.INTER_AREA))

    def exposure_poses(self, oMc: pin.SE3, twist: np.ndarray | None) -> list[pin.SE3]:
        """The camera poses averaged over the exposure: enough that the image moves < 1 px between them."""
        T = self.settings.exposure_s
        if twist is None or T <= 0.0 or not np.any(np.asarray(twist) != 0.0):
            return [oMc]
        twist = np.asarray(twist, dtype=float)
        a, b = _se3_exp(oMc, twist, -0.5 * T), _se3_exp(oMc, twist, 0.5 * T)
        ends = [self.camera.project(p, self.problem.target_points) for p in (a, b)]
        if not (ends[0].all_in_front and ends[1].all_in_front):
            n = MAX_EXPOSURE_SAMPLES
        else:
            move = np.max(np.linalg.norm(self.camera.to_pixels(ends[1].xy) - self.camera.to_pixels(ends[0].xy),
                                         axis=1))
            n = int(min(MAX_EXPOSURE_SAMPLES, max(1, math.ceil(move))))
        return [_se3_exp(oMc, twist, T * ((i + 0.5) / n - 0.5)) for i in range(n)]

    # --- images -----------------------------------------------------------------------------------
    def _render_region(self, oMc: pin.SE3, twist: np.ndarray | None
                       ) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
        """The region the pattern covers and its noiseless image there (motion and defocus blur included)."""
        poses = self.exposure_poses(oMc, twist)
        regions = [r for r in (self._region(p) for p in poses) if r is not None]
        if not regions:
            return None
        roi = (min(r[0] for r in regions), min(r[1] for r in regions),
               max(r[2] for r in regions), max(r[3] for r in regions))
        acc = self._draw(poses[0], roi)
        for p in poses[1:]:
            acc += self._draw(p, roi)
        if len(poses) > 1:
            acc *= 1.0 / len(poses)
        if self.settings.blur_px > 0.0:
            acc = cv2.GaussianBlur(acc, (0, 0), self.settings.blur_px, borderType=cv2.BORDER_REPLICATE)
        return roi, acc

    def render_float(self, oMc: pin.SE3, twist: np.ndarray | None = None) -> np.ndarray:
        """The noiseless image (float32 grey levels, H×W): pattern, lens, motion and defocus blur."""
        img = self._background.copy()
        drawn = self._render_region(oMc, twist)
        if drawn is not None:
            (x0, y0, x1, y1), acc = drawn
            img[y0:y1, x0:x1] = acc
        return img

    def finish(self, image: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Sensor noise and 8-bit rounding of a float image (H×W grey levels)."""
        sigma = self.settings.image_noise
        image = np.asarray(image, dtype=np.float32)
        if sigma <= 0.0:
            return cv2.add(image, 0.0, dtype=cv2.CV_8U)
        gen = rng if rng is not None else np.random.default_rng(self.problem.sim.seed)
        cv2.setRNGSeed(int(gen.integers(0, 2**31 - 1)))
        noise: np.ndarray = self._noise if image.shape == self._noise.shape else np.empty(image.shape, np.float32)
        cv2.randn(noise, 0.0, sigma)  # type: ignore[call-overload]  # (stubs want a tuple mean)
        return cv2.add(image, noise, dtype=cv2.CV_8U)

    def render(self, oMc: pin.SE3, twist: np.ndarray | None = None,
               rng: np.random.Generator | None = None, noise: NoiseBank | None = None) -> np.ndarray:
        """The 8-bit grey image (H×W uint8) the true camera takes at pose ``oMc`` moving with ``twist``.

        Same as ``finish(render_float(...))``, without building the noiseless full frame. The sensor
        noise is fresh from ``rng`` (default: seeded from ``sim.seed``), or, given a ``noise`` bank
        (``noise.NoiseBank``, what ``RenderedSensor`` uses), the bank's window at an offset drawn from
        ``rng``.
        """
        drawn = self._render_region(oMc, twist)
        sigma = self.settings.image_noise
        if sigma <= 0.0:
            out = np.full((self.height, self.width), round(BACKGROUND_LEVEL), np.uint8)
            if drawn is not None:
                (x0, y0, x1, y1), acc = drawn
                out[y0:y1, x0:x1] = cv2.add(acc, 0.0, dtype=cv2.CV_8U)
            return out
        gen = rng if rng is not None else np.random.default_rng(self.problem.sim.seed)
        if noise is not None:
            if noise.shape != (self.height, self.width) or noise.sigma != sigma:
                raise ValueError(f"noise: expected a bank of sigma {sigma} for {self.height}x{self.width} frames, "
                                 f"got sigma {noise.sigma} for {noise.shape[0]}x{noise.shape[1]}")
            at = noise.offset(gen)
            field = noise.window(at)
            out = noise.window_u8(at)
        else:
            cv2.setRNGSeed(int(gen.integers(0, 2**31 - 1)))
            cv2.randn(self._noise, 0.0, sigma)  # type: ignore[call-overload]  # (stubs want a tuple mean)
            field = self._noise
            out = np.asarray(cv2.add(field, BACKGROUND_LEVEL, dtype=cv2.CV_8U))
        if drawn is not None:
            (x0, y0, x1, y1), acc = drawn
            cv2.add(acc, field[y0:y1, x0:x1], dst=out[y0:y1, x0:x1], dtype=cv2.CV_8U)
        return out

    def apply_camera(self, ideal: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Turn an ideal pinhole image rendered elsewhere (the MuJoCo twin's) into this camera's frame.

        Applies the true lens distortion, the defocus blur and the sensor noise; ``ideal`` is H×W grey
        (uint8 or float) from a pinhole camera with the problem's intrinsics.
        """
        img: np.ndarray = np.asarray(ideal, dtype=np.float32)
        if img.shape != (self.height, self.width):
            raise ValueError(f"expected an image of {self.height}x{self.width} pixels, got {img.shape}")
        if self.distorted:
            if self._fixed_image is None:  # the lens map into an H×W ideal image, fixed point, converted once
                grid = self.undistorted_grid()
                self._fixed_image = cv2.convertMaps(grid[..., 0], grid[..., 1], cv2.CV_16SC2)
            fixed, frac = self._fixed_image
            img = np.asarray(cv2.remap(img, fixed, frac, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                       borderValue=(BACKGROUND_LEVEL,) * 4))
        if self.settings.blur_px > 0.0:
            img = np.asarray(cv2.GaussianBlur(img, (0, 0), self.settings.blur_px, borderType=cv2.BORDER_REPLICATE))
        return self.finish(img, rng)


_CACHE: OrderedDict[int, tuple[Problem, Renderer]] = OrderedDict()


def renderer_for(problem: Problem) -> Renderer:
    """A cached Renderer for this problem object (its texture and lens maps are reused)."""
    key = id(problem)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is problem:
        _CACHE.move_to_end(key)
        return hit[1]
    r = Renderer(problem)
    _CACHE[key] = (problem, r)
    while len(_CACHE) > 8:
        _CACHE.popitem(last=False)
    return r


def render(problem: Problem, oMc: pin.SE3, *, twist: np.ndarray | None = None,
           rng: np.random.Generator | None = None) -> np.ndarray:
    """The 8-bit grey image (H×W uint8) the true camera sees of the problem's target from pose ``oMc``.

    ``twist`` (v, ω in the camera frame) is the camera's velocity during the exposure
    (``perception.exposure_s``; motion blur); ``rng`` draws the sensor noise (default: seeded from
    ``sim.seed``, so repeated calls give the same image). A non-planar target is a ProblemError.
    """
    return renderer_for(problem).render(oMc, twist, rng)
