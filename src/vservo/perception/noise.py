"""Sensor noise for a stream of frames: a bank of Gaussian noise drawn once per run (docs/perception.md).

Drawing a fresh 640×480 Gaussian field costs about 0.7 ms, more than rendering the target
does, so the ``RenderedSensor`` draws a bank of ``BANK_SCALE``² frames' worth of N(0, σ²) values
once per run (from the run's generator, so a run's images depend only on its seed; 6 MB at
640×480 with its 8-bit copy; runs of the same seed share it) and gives each frame the frame-sized
window of the bank at an offset drawn uniformly from the same generator (among the offsets far
enough from the last one, below).

What that noise is, honestly:

- per pixel and per frame, exactly Gaussian N(0, σ²) (each value is one of cv2.randn's draws);
- within a frame, independent from pixel to pixel (the window's values are distinct draws);
- between frames, NOT independent: two frames whose windows overlap share values, shifted by the
  difference of their offsets, and two frames given the same offset (probability
  1 / (((BANK_SCALE - 1) H + 1) ((BANK_SCALE - 1) W + 1)), 1 in about 308,000 at 640×480) have the
  same noise. Consecutive windows are drawn at least ``MIN_SHIFT_PX`` apart (in rows or in columns),
  so a tracker that matches small windows between consecutive frames (Lucas–Kanade, 15 px over 2
  pyramid levels) never meets the last frame's noise at a small shift; a study of the noise's
  statistics over many frames would still see that they are not independent.

``Renderer.render`` without a bank draws fresh, independent noise for every frame.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

BANK_SCALE = 2  # the bank is BANK_SCALE times the frame along each axis
MIN_SHIFT_PX = 64  # consecutive frames' windows are at least this far apart along one axis
OFFSET_BATCH = 256  # offsets drawn from the generator at a time


@lru_cache(maxsize=2)
def _bank(shape: tuple[int, int], sigma: float, background: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The bank's float32 N(0, sigma²) values (cv2.randn seeded with ``seed``) and its 8-bit frame levels
    (background + noise, rounded); read-only, shared by the banks of the same draw."""
    values = np.empty(shape, np.float32)
    cv2.setRNGSeed(seed)
    cv2.randn(values, 0.0, sigma)  # type: ignore[call-overload]  # (stubs want a tuple mean)
    values_u8 = np.asarray(cv2.add(values, background, dtype=cv2.CV_8U))
    values.flags.writeable = False
    values_u8.flags.writeable = False
    return values, values_u8


class NoiseBank:
    """N(0, ``sigma``²) noise for frames of ``shape`` (H, W), sampled from one pre-drawn bank.

    ``background`` is the level of the pixels no target covers: ``window_u8`` gives it with the
    window's noise already added and rounded to 8 bits (as ``cv2.add(noise, background)`` would).
    """

    def __init__(self, shape: tuple[int, int], sigma: float, rng: np.random.Generator, background: float,
                 scale: int = BANK_SCALE) -> None:
        if sigma <= 0.0:
            raise ValueError(f"sigma: expected a positive noise level, got {sigma}")
        if scale < 1:
            raise ValueError(f"scale: expected a bank at least one frame wide, got {scale}")
        self.shape = (int(shape[0]), int(shape[1]))
        self.sigma = float(sigma)
        self.background = float(background)
        h, w = self.shape
        # the same draw gives the same bank: runs of one seed share it (drawing one costs about 5 ms)
        self.values, self.values_u8 = _bank((scale * h, scale * w), self.sigma, self.background,
                                            int(rng.integers(0, 2**31 - 1)))
        self._span = ((scale - 1) * h + 1, (scale - 1) * w + 1)
        self._last: tuple[int, int] | None = None
        self.min_shift = min(MIN_SHIFT_PX, max(self._span) // 4)
        self._draws: list[int] = []  # offsets drawn ahead (as codes row · columns + column), from _draws_rng
        self._draws_rng: np.random.Generator | None = None

    def offset(self, rng: np.random.Generator) -> tuple[int, int]:
        """The next frame's window (row, column) in the bank: uniform over the windows at least
        ``min_shift`` px from the last one along one axis (``MIN_SHIFT_PX``, or a quarter of the
        longer span of offsets for small frames)."""
        if rng is not self._draws_rng:
            self._draws, self._draws_rng = [], rng
        for _ in range(64):
            if not self._draws:  # drawn OFFSET_BATCH at a time: one draw costs as much as a batch
                self._draws = rng.integers(self._span[0] * self._span[1], size=OFFSET_BATCH).tolist()[::-1]
            dy, dx = divmod(self._draws.pop(), self._span[1])
            last = self._last
            if last is None or max(abs(dy - last[0]), abs(dx - last[1])) >= self.min_shift:
                break
        self._last = (dy, dx)
        return dy, dx

    def window(self, at: tuple[int, int]) -> np.ndarray:
        """The float32 noise (H×W view) of the window at ``at``."""
        dy, dx = at
        return self.values[dy:dy + self.shape[0], dx:dx + self.shape[1]]

    def window_u8(self, at: tuple[int, int]) -> np.ndarray:
        """A new H×W uint8 frame: the background plus the window's noise, rounded (a copy, safe to write)."""
        dy, dx = at
        return self.values_u8[dy:dy + self.shape[0], dx:dx + self.shape[1]].copy()
