"""The 8-bit grey image the true camera sees of a planar target (docs/perception.md).

Exact for planar targets. A pixel integrates the light over its area, as a sensor's pixel does: the
pattern's regions (its white rectangle, its black cells or dots; ``outline.py``) are mapped through
the plane-to-image homography and the true lens (k1 k2 p1 p2 k3, OpenCV's model), and every pixel
gets the background plus each region's contrast times the exact area of the region inside it
(``coverage.py``). Only the region the target covers is drawn; the rest of the frame is a uniform
background. Then, in this order: motion blur (the average of the images seen from the poses the
camera passes through during the exposure, centred on the frame's instant), defocus blur (Gaussian,
sigma ``blur_px``), sensor noise (Gaussian, sigma ``image_noise`` grey levels; fresh per frame, or a
window of a per-run ``noise.NoiseBank``) and rounding to 8 bits.

Where mapping the outline is not safe (the plane reaching behind the camera, or the outline where
the lens model may fold), the sampled path draws instead: every pixel looks up a box-filtered
texture of the pattern through the homography, after the lens has been undone for that pixel by a
map computed once per camera (``lensmap.py``); a pixel whose 3×3 neighbourhood is flat gets its
level, the others the mean of s² samples over their area (``sampling.py``; s = ``supersample``, the
texels project to between 0.7 and 1 subpixel where the target is nearest to the camera). It
converges to the exact path as s grows (a test checks it).
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict

import cv2
import numpy as np
import pinocchio as pin

from ..problem import Problem
from .coverage import polygon_coverage
from .lens import distort_normalised, distort_pixels
from .lensmap import COARSE_STEP, NOWHERE, LensMaps, bend_within, lens_maps
from .noise import NoiseBank
from .outline import (
    MAX_DRAWN_PX,
    Polygons,
    apply_homography,
    depth_and_reach,
    outline_polygons,
    project_to_image,
    side_pieces,
)
from .patterns import PlanarTarget, draw_texture, planar_target
from .sampling import SubpixelSamples

BLACK_LEVEL = 30.0  # grey level of the pattern's black parts
WHITE_LEVEL = 220.0  # ... of its white parts (below 255, so noise is not clipped)
BACKGROUND_LEVEL = 110.0  # everything that is not the target's plane
MIN_DEPTH_M = 1e-3  # a pattern corner nearer than this (or behind) switches to the per-pixel ray test
MAX_TEXELS = 8192  # cap on a texture's side
MAX_EXPOSURE_SAMPLES = 16  # poses averaged over an exposure, at most
SAG_TOLERANCE_PX = 0.01  # how far the outline's chords may stray from the curves the lens makes of its sides
MAX_SIDE_PIECES = 32  # at most this many pieces a side (beyond the lens's bend bound: this many)
SUPERSAMPLE = 2  # each edge pixel averages SUPERSAMPLE² samples of the pattern (its area, as a sensor's pixel does)


def defocus(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Defocus blur: a Gaussian of ``sigma_px`` over a kernel of radius round(3σ) px (at least 1), which
    leaves out less than 0.3% of the light (0.04% at σ = 0.7 px); the image's border is replicated."""
    radius = max(1, round(3.0 * sigma_px))
    return np.asarray(cv2.GaussianBlur(image, (2 * radius + 1, 2 * radius + 1), sigma_px,
                                       borderType=cv2.BORDER_REPLICATE))


def _axis_aligned(pts: np.ndarray) -> bool:
    """Whether 4 corners (TL, TR, BR, BL) form a rectangle aligned with the plane's axes (to 1e-6 of a side)."""
    tl, tr, br, bl = pts
    side = float(np.linalg.norm(tr - tl))
    return bool(abs(tl[1] - tr[1]) + abs(bl[1] - br[1]) + abs(tl[0] - bl[0]) + abs(tr[0] - br[0]) < 1e-6 * side)


@dataclasses.dataclass(frozen=True)
class _Texture:
    """One resolution of the pattern: grey levels (float32 and rounded to 8 bits), its texel -> plane map
    and its texels per metre."""

    grey: np.ndarray
    grey_u8: np.ndarray
    texel_to_plane: np.ndarray
    ppm: float


@dataclasses.dataclass(frozen=True)
class _View:
    """The target seen from one camera pose."""

    key: np.ndarray  # the pose's homogeneous matrix
    cMp: pin.SE3
    pc: np.ndarray  # (36, 3) samples of the pattern's outline in the camera frame
    z_near: float  # their smallest depth
    plane_to_camera: np.ndarray  # 3×3 [r1 r2 t]: plane (x, y, 1) -> camera coordinates
    outline: np.ndarray | None  # (M, 2) the outline's chain in image pixels; None: not safe to draw
    polygons: Polygons | None  # the outline that chain is of (its sides cut as the view needs)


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
        self._samples = SubpixelSamples(self.supersample)
        self._kernel = np.ones((3, 3), np.uint8)
        self._maps: LensMaps | None = None  # the true lens's maps (shared by the renderers of this camera)
        self._canvas = np.zeros((0, 0), np.uint8)  # the ideal image's reachable range; background outside the box
        self._last_view: _View | None = None
        self._focal = (float(self.camera.fx), float(self.camera.fy))
        self._centre = (float(self.camera.cx), float(self.camera.cy))
        self._fixed_image: tuple[np.ndarray, np.ndarray] | None = None  # apply_camera's lens map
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
            self._outline_p = apply_homography(self._to_plane, edge * np.array(extent))
        self._polygons: dict[int, Polygons] = {}
        self._longest_m = self._outline_polygons(1).longest_m

    def _outline_polygons(self, pieces: int) -> Polygons:
        """The pattern's outline on the target's plane, each side of a cell cut into ``pieces`` (cached)."""
        if pieces not in self._polygons:
            self._polygons[pieces] = outline_polygons(self._drawn, self._to_plane, pieces,
                                                      WHITE_LEVEL - BACKGROUND_LEVEL, BLACK_LEVEL - WHITE_LEVEL)
        return self._polygons[pieces]

    # --- geometry ---------------------------------------------------------------------------------
    def _view(self, oMc: pin.SE3) -> _View:
        """What one pose asks for several times a frame (remembered for the last pose)."""
        view = self._last_view
        if view is not None and np.array_equal(view.key, oMc.homogeneous):
            return view
        cMp = oMc.actInv(self.target.oMp)
        plane_to_camera = np.ascontiguousarray(cMp.homogeneous[:3, [0, 1, 3]])  # (x, y, 1) on the plane -> camera
        pc = self._outline_p @ plane_to_camera[:, :2].T + plane_to_camera[:, 2]
        z_near = float(pc[:, 2].min())
        view = _View(oMc.homogeneous.copy(), cMp, pc, z_near, plane_to_camera,
                     *self._project_outline(z_near, plane_to_camera))
        self._last_view = view
        return view

    def _texture(self, z_near: float) -> _Texture:
        """The cached texture fine enough for a view whose nearest outline point is at depth ``z_near``
        (one texel per subpixel there, unless ``MAX_TEXELS`` caps it)."""
        needed = self.supersample * max(self.camera.fx, self.camera.fy) / max(z_near, MIN_DEPTH_M)
        level = math.ceil(2.0 * math.log2(needed / self._base_ppm) - 1e-9)
        level = min(level, math.floor(2.0 * math.log2(MAX_TEXELS / max(self.target.extent_m) / self._base_ppm)))
        if level not in self._textures:
            ppm = self._base_ppm * 2.0 ** (level / 2.0)
            tex = BLACK_LEVEL + (WHITE_LEVEL - BLACK_LEVEL) / 255.0 * draw_texture(self._drawn, ppm)
            self._textures[level] = _Texture(tex.astype(np.float32), np.clip(np.rint(tex), 0, 255).astype(np.uint8),
                                             self._to_plane @ self._drawn.texel_to_plane(ppm), ppm)
        return self._textures[level]

    def homography(self, oMc: pin.SE3, texel_to_plane: np.ndarray | None = None) -> np.ndarray:
        """3×3 map from plane (x, y) in m (or texels, given their map to the plane) to ideal pixels at ``oMc``."""
        Hp = self.K @ self._view(oMc).plane_to_camera
        return Hp if texel_to_plane is None else Hp @ texel_to_plane

    def undistorted_grid(self) -> np.ndarray:
        """(H, W, 2) float32: for every pixel of the true (distorted) image, the ideal pinhole pixel it sees."""
        return self._lens_maps().grid

    def _lens_maps(self) -> LensMaps:
        if self._maps is None:
            self._maps = lens_maps(self.camera, self.dist)
            # each frame draws the pattern's box into the canvas of the ideal image (background elsewhere)
            self._canvas = np.full(self._maps.canvas_shape, round(BACKGROUND_LEVEL), np.uint8)
        return self._maps

    def distort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels (n, 2) -> where the true lens puts them in the image."""
        return distort_pixels(uv, self.camera, tuple(self.dist))

    def _region(self, oMc: pin.SE3) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) of the image the pattern can cover at ``oMc`` (padded), None if off-image."""
        view = self._view(oMc)
        if view.outline is not None and view.polygons is not None:  # the box of the pattern's rectangle
            rect = view.outline[:view.polygons.rectangle]
            return self._padded_box(rect.min(axis=0), rect.max(axis=0))
        pc = view.pc
        if np.any(pc[:, 2] <= MIN_DEPTH_M):
            if np.all(pc[:, 2] <= MIN_DEPTH_M):
                return None
            return (0, 0, self.width, self.height)
        xy = pc[:, :2] / pc[:, 2:3]
        uv = self.camera.to_pixels(xy)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        if self.distorted:
            maps = self._lens_maps()
            if float(np.max(np.sum(xy * xy, axis=1))) <= maps.r2_seen:
                # the outline lies where the lens is undone for some pixel: the lens puts it here (its
                # sides bend by well under a pixel between the 9 samples a side; the pad covers that)
                uv = self.camera.to_pixels(distort_normalised(xy, self.dist))
                lo, hi = uv.min(axis=0), uv.max(axis=0)
            else:  # farther out the lens model may fold: the pixels whose ideal point is near the outline
                c = maps.coarse
                g = COARSE_STEP
                inside = ((c[..., 0] >= lo[0] - g) & (c[..., 0] <= hi[0] + g)
                          & (c[..., 1] >= lo[1] - g) & (c[..., 1] <= hi[1] + g))
                rows, cols = np.nonzero(inside)
                if rows.size == 0:
                    return None
                lo = np.array([cols.min() - 1, rows.min() - 1]) * COARSE_STEP
                hi = np.array([cols.max() + 1, rows.max() + 1]) * COARSE_STEP
        return self._padded_box(lo, hi)

    def _padded_box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[int, int, int, int] | None:
        """The image's box around pixels lo..hi, padded for the blur and the edges' anti-aliasing."""
        pad = 2 + math.ceil(3.0 * self.settings.blur_px)
        x0, y0 = max(0, math.floor(lo[0]) - pad), max(0, math.floor(lo[1]) - pad)
        x1, y1 = min(self.width, math.ceil(hi[0]) + pad + 1), min(self.height, math.ceil(hi[1]) + pad + 1)
        if x0 >= x1 or y0 >= y1:
            return None
        return (x0, y0, x1, y1)

    def _ideal_box(self, oMc: pin.SE3) -> tuple[int, int, int, int] | None:
        """The box of the ideal (undistorted) image that the pattern covers and the camera's pixels see."""
        seen_lo, seen_hi = self._lens_maps().ideal_range
        pc = self._view(oMc).pc
        uv = self.camera.to_pixels(pc[:, :2] / pc[:, 2:3])
        lo = np.maximum(seen_lo, uv.min(axis=0)) - 2.0
        hi = np.minimum(seen_hi, uv.max(axis=0)) + 2.0
        if np.any(lo >= hi):
            return None
        return (math.floor(lo[0]), math.floor(lo[1]), math.ceil(hi[0]) + 1, math.ceil(hi[1]) + 1)

    def _draw(self, oMc: pin.SE3, roi: tuple[int, int, int, int]) -> np.ndarray:
        """The sharp image of the pattern at ``oMc`` over ``roi`` (float32 grey levels): each pixel's level
        averaged over its area, exactly from the outline's polygons (``coverage.py``) where drawing them
        is safe, otherwise from s² samples of the texture at the pixels an edge may touch (with a lens,
        over the area of the ideal pixel each sees: the lens map linearised over the pixel)."""
        view = self._view(oMc)
        if view.outline is not None:
            return self._cover(view, roi)
        texture = self._texture(view.z_near)
        H = self.homography(oMc, texture.texel_to_plane)
        if view.z_near <= MIN_DEPTH_M:
            return self._samples.draw_through(H, texture.grey, roi, BACKGROUND_LEVEL, NOWHERE,
                                              self.undistorted_grid() if self.distorted else None)
        sharp, band = self._classify_by_image(oMc, H, texture, roi)
        self._sample_area(sharp, band, roi, H, texture.grey)
        return sharp

    def _cover(self, view: _View, roi: tuple[int, int, int, int]) -> np.ndarray:
        """The region ``roi`` from the outline's polygons drawn through the pose and the lens: background,
        plus each loop's contrast times the area of each pixel it covers."""
        assert view.outline is not None
        x0, y0, x1, y1 = roi
        uv = view.outline - np.array([x0, y0], dtype=float)
        polygons = view.polygons
        assert polygons is not None
        rect = uv[:polygons.rectangle + 1]  # (closed by its first vertex again)
        image_area = float(np.dot(rect[:-1, 0], rect[1:, 1]) - np.dot(rect[1:, 0], rect[:-1, 1]))
        flip = float(np.sign(image_area * polygons.plane_area))  # -1 where the view mirrors the plane
        sharp = polygon_coverage(uv, flip * polygons.contrast, (y1 - y0, x1 - x0), BACKGROUND_LEVEL)
        maps = self._lens_maps() if self.distorted else None
        if maps is not None and maps.bad is not None:
            sharp[maps.bad[y0:y1, x0:x1]] = BACKGROUND_LEVEL  # pixels the lens model cannot undo see nothing
        return sharp

    def _project_outline(self, z_near: float, plane_to_camera: np.ndarray
                         ) -> tuple[np.ndarray, Polygons] | tuple[None, None]:
        """The outline's chain in image pixels (M, 2) for a view (its nearest depth and plane -> camera
        map), with the outline it is of, its sides cut so that the lens bends none of them by more
        than SAG_TOLERANCE_PX (``outline.side_pieces``); or (None, None) where drawing it is not safe: part of the
        plane at or behind the camera, or a vertex where the lens model may fold."""
        if z_near <= MIN_DEPTH_M:
            return None, None
        # The other vertices lie inside the pattern's rectangle: in front of the camera if its corners
        # are, and (r² being convex over the rectangle's convex image) nearer the axis than one of them.
        depth, r2 = depth_and_reach(self._outline_polygons(1).corners, plane_to_camera)
        if not depth > MIN_DEPTH_M:  # (also NaN)
            return None, None
        if self.distorted and r2 > self._lens_maps().r2_outline:
            return None, None  # the lens model may fold there
        polygons = self._outline_polygons(self._pieces(z_near, r2))
        uv, far = project_to_image(polygons.chain, plane_to_camera, self.dist, self._focal, self._centre)
        if not far < MAX_DRAWN_PX:
            return None, None
        return uv, polygons

    def _pieces(self, z_near: float, r2: float) -> int:
        """How finely to cut the outline's sides for a view (``outline.side_pieces``): not at all without a lens."""
        if not self.distorted:
            return 1  # straight sides stay straight
        return side_pieces(self._longest_m, z_near, r2, max(self.camera.fx, self.camera.fy),
                           bend_within(self._lens_maps(), r2), SAG_TOLERANCE_PX, MAX_SIDE_PIECES)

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
            maps = self._lens_maps()
            ox, oy = maps.canvas_origin
            ch, cw = self._canvas.shape
            X0, Y0 = max(box[0] - ox, 0), max(box[1] - oy, 0)  # the box in the canvas
            X1, Y1 = min(box[2] - ox, cw), min(box[3] - oy, ch)
            if X0 >= X1 or Y0 >= Y1:
                return np.full((size[1], size[0]), BACKGROUND_LEVEL, np.float32), np.zeros((size[1], size[0]), np.uint8)
            view = self._canvas[Y0:Y1, X0:X1]
            shift = np.array([[1.0, 0.0, -X0 - ox], [0.0, 1.0, -Y0 - oy], [0.0, 0.0, 1.0]])
            cv2.warpPerspective(texture.grey_u8, shift @ H, (X1 - X0, Y1 - Y0), dst=view, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=bg)
            fixed, frac = maps.fixed
            # the canvas's edge is background (its margin is never drawn): replicating it is the background,
            # and cv2.remap is faster so than with a constant border
            coarse_u8 = cv2.remap(self._canvas, fixed[y0:y1, x0:x1], frac[y0:y1, x0:x1], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)
            view[...] = round(BACKGROUND_LEVEL)  # the canvas is background outside the box again
        return coarse_u8.astype(np.float32), cv2.morphologyEx(coarse_u8, cv2.MORPH_GRADIENT, self._kernel)

    def _sample_area(self, sharp: np.ndarray, band: np.ndarray, roi: tuple[int, int, int, int], H: np.ndarray,
                     tex: np.ndarray) -> None:
        """Overwrite ``sharp`` (over ``roi``) with the area average of the pixels ``band`` marks (nonzero)."""
        lens = self._lens_maps().rows if self.distorted else None
        self._samples.average(sharp, band, (roi[0], roi[1]), H, tex, BACKGROUND_LEVEL, lens, self.width)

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
            acc = defocus(acc, self.settings.blur_px)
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
            img = defocus(img, self.settings.blur_px)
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
