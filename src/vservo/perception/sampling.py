"""The pattern averaged over a pixel's area from s² subpixel samples of the texture: the renderer's
sampled path, where its exact one (``coverage.py``) is not safe (docs/perception.md).

A sensor's pixel integrates the light over its area. The sampled path gives each pixel an edge may touch
the mean of ``SubpixelSamples.count`` samples of the box-filtered texture at the centres of an s×s
grid over the pixel; with a lens, over the ideal pixel it sees (the lens map linearised over the
pixel, from its per-pixel rows ``x, y, dx/du, dx/dv, dy/du, dy/dv, 1``). A plane that passes behind
the camera is drawn by per-subpixel rays instead (``draw_through``).
"""

from __future__ import annotations

import cv2
import numpy as np

REMAP_COLS = 32000  # columns of a map cv2.remap takes at once (it needs fewer than 2^15)


def inverse3(H: np.ndarray) -> np.ndarray:
    """The inverse of a 3×3 projective map up to scale (its adjugate), scaled to a largest entry of 1."""
    (a, b, c), (d, e, f), (g, h, i) = H.tolist()
    adj = np.array([[e * i - f * h, c * h - b * i, b * f - c * e], [f * g - d * i, a * i - c * g, c * d - a * f],
                    [d * h - e * g, b * g - a * h, a * e - b * d]])
    return adj / np.abs(adj).max()


class SubpixelSamples:
    """The s×s sample grid of a pixel (``supersample`` = s) as linear maps of a pixel's coordinates."""

    def __init__(self, supersample: int) -> None:
        self.supersample = int(supersample)
        off = (np.arange(self.supersample, dtype=np.float64) + 0.5) / self.supersample - 0.5
        self.offsets = np.stack(np.meshgrid(off, off), axis=-1).reshape(-1, 2)  # (s², 2)
        self.count = len(self.offsets)
        # each sample k as a linear map of (x, y, 1) ...
        self.plain_rows = np.array([[[1.0, 0.0, ou], [0.0, 1.0, ov], [0.0, 0.0, 1.0]] for ou, ov in self.offsets])
        # ... or of a lens row (x, y, dx/du, dx/dv, dy/du, dy/dv, 1)
        self.lens_rows = np.array([[[1.0, 0.0, ou, ov, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, ou, ov, 0.0],
                                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]] for ou, ov in self.offsets])

    def average(self, sharp: np.ndarray, band: np.ndarray, origin: tuple[int, int], H: np.ndarray, tex: np.ndarray,
                background: float, lens: np.ndarray | None = None, image_width: int = 0) -> None:
        """Overwrite ``sharp`` (a region whose corner is image pixel ``origin``) with the area average of
        the texture ``tex`` at the pixels ``band`` marks (nonzero). ``H``: texels -> ideal pixels;
        ``lens``: the (H·W, 7) per-pixel lens rows of an image ``image_width`` wide (None: no lens)."""
        found = cv2.findNonZero(band)
        if found is None:
            return
        found = np.asarray(found, dtype=np.intp).reshape(-1, 2)
        xs, ys = found[:, 0] + origin[0], found[:, 1] + origin[1]
        Hinv = inverse3(H)  # (a projective map: any scale; one with entries up to 1 suits float32)
        if lens is not None:
            rows = lens.take(ys * image_width + xs, axis=0)
            maps = Hinv @ self.lens_rows  # (s², 3, 7): sample k's homogeneous texel coordinates
        else:
            rows = np.column_stack([xs, ys, np.ones(len(xs))]).astype(np.float32)
            maps = Hinv @ self.plain_rows  # (s², 3, 3)
        s2 = self.count
        # (s², 3, N); a contiguous right operand keeps OpenBLAS on one thread (threads cost more here)
        h = (maps.reshape(3 * s2, -1).astype(np.float32) @ np.ascontiguousarray(rows.T)).reshape(s2, 3, -1)
        tx, ty = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]  # (s², N) texel coordinates of the samples
        bg = (background,) * 4
        vals = np.concatenate([
            cv2.remap(tex, tx[:, i:i + REMAP_COLS], ty[:, i:i + REMAP_COLS], cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=bg) for i in range(0, tx.shape[1], REMAP_COLS)],
            axis=1)
        sharp.reshape(-1)[found[:, 1] * sharp.shape[1] + found[:, 0]] = vals.sum(axis=0) * np.float32(1.0 / s2)

    def draw_through(self, H: np.ndarray, tex: np.ndarray, roi: tuple[int, int, int, int], background: float,
                     nowhere: float, grid: np.ndarray | None = None) -> np.ndarray:
        """The region ``roi`` when the target's plane passes behind the camera: per-subpixel rays, those
        meeting the plane behind the camera see ``background``; ``grid``: the lens's (H, W, 2) ideal
        pixel per image pixel (None: no lens)."""
        x0, y0, x1, y1 = roi
        s = self.supersample
        size = (x1 - x0, y1 - y0)
        big = (size[0] * s, size[1] * s)
        if grid is not None:
            ideal = cv2.resize(grid[y0:y1, x0:x1], big, interpolation=cv2.INTER_LINEAR)
        else:
            vv, uu = np.mgrid[0:big[1], 0:big[0]].astype(np.float32)
            ideal = np.dstack([(uu + 0.5) / s - 0.5 + x0, (vv + 0.5) / s - 0.5 + y0]).astype(np.float32)
        Hinv = np.linalg.inv(H)
        maps = cv2.perspectiveTransform(np.ascontiguousarray(ideal), Hinv)
        w = Hinv[2, 0] * ideal[..., 0] + Hinv[2, 1] * ideal[..., 1] + Hinv[2, 2]
        maps[w <= 0] = nowhere
        fine = cv2.remap(tex, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(background,) * 4)
        return np.asarray(cv2.resize(fine, size, interpolation=cv2.INTER_AREA))
