"""Soft rows on what the camera sees: visibility of every feature, and the camera retreat (docs/conventions.md).

Linearisations of the QP rows (each keeps the *next* measured state inside the bound to first order):

- ``VisibilityLimit``: ``uv_{k+1} ≈ uv + dt·diag(fx, fy)·(L J u)`` per feature, kept
  ``image_margin_px`` inside every border (intrinsics of the controller's camera model).
- ``RetreatLimit``: ``mean Z_{k+1} ≈ mean Z + dt·mean(Ż)``, ``Ż = −v_z − Z (w_x y − w_y x)``,
  ``v = J u``, on the controller's depths (``state.depth``), below ``reference + retreat_max_m``
  with reference = max(mean start depth, mean goal depth) (docs/conventions.md).

The MPC forms bound the predicted pixels and mean depth of each stage directly.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from .base import RowConstraint, image_jacobian

if TYPE_CHECKING:
    from ..camera import PinholeCamera
    from ..problem import Problem
    from ..state import ServoState


class VisibilityLimit(RowConstraint):
    """Every feature stays ``margin_px`` inside the image over the next step (soft).

    Rows per feature i, in pixels: ``u_i + dt·fx·(L J u)_{x,i} <= width − margin`` (``right``),
    ``>= margin`` (``left``), and likewise ``bottom``/``top`` with fy and the height.
    ``activation_px``: a feature farther than this from every border gets its rows relaxed to a
    large finite bound (``INACTIVE``), which keeps the row count, and the solver's sparsity, fixed.
    A feature missing from the frame (not in ``state.index``) gets inactive rows the same way: the
    rows of the m usable features are built from their measurements, in their own slots.
    """

    name = "visibility"
    soft = True
    reads: ClassVar[frozenset[str]] = frozenset({"xy"})
    #: right-hand side of an inactive row (finite: some QP backends reject inf in h)
    INACTIVE = 1e9

    def __init__(self, camera: PinholeCamera, n_points: int, nv: int, margin_px: float = 0.0,
                 activation_px: float = np.inf, gain: float = 1.0) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"VisibilityLimit: gain must be in (0, 1], got {gain!r}")
        self.gain = float(gain)
        if 2 * margin_px >= min(camera.width, camera.height):
            raise ValueError(f"VisibilityLimit: image_margin_px={margin_px} leaves no room in a "
                             f"{camera.width}x{camera.height} image")
        self.camera, self.n, self.nv = camera, int(n_points), int(nv)
        self.margin, self.activation = float(margin_px), float(activation_px)
        self._scale = np.tile([camera.fx, camera.fy], self.n)  # d pixel / d normalised, per row of L
        self._hi = np.tile([camera.width - margin_px, camera.height - margin_px], self.n)
        self._lo = np.full(2 * self.n, float(margin_px))
        self._c = np.tile([camera.cx, camera.cy], self.n)
        self._dt: float | None = None
        self._dtscale = np.zeros((0, 1))

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> VisibilityLimit:
        return cls(problem.controller_camera, problem.n_points, problem.controller_robot.nv,
                   problem.limits.image_margin_px, **options)

    @property
    def row_names(self) -> list[str]:
        hi = [f"{self.name}[p{i}.{s}]" for i in range(self.n) for s in ("right", "bottom")]
        lo = [f"{self.name}[p{i}.{s}]" for i in range(self.n) for s in ("left", "top")]
        return hi + lo

    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        m = 2 * self.n
        G, h = out if out is not None else (np.empty((2 * m, self.nv)), np.empty(2 * m))
        if self._dt != dt:
            self._dt, self._dtscale = dt, (dt * self._scale)[:, None]
        if state.index.size != self.n:
            return self._partial_rows(state, G, h)
        np.multiply(self._dtscale, image_jacobian(state), out=G[:m])  # pixel motion over the step per unit u
        np.negative(G[:m], out=G[m:])
        uv = state.pixels.reshape(-1)
        np.subtract(self._hi, uv, out=h[:m])
        np.subtract(uv, self._lo, out=h[m:])
        far2 = None
        if self.activation != np.inf:
            # A feature's rows count only within activation_px of a border.
            far = np.minimum(h[:m], h[m:]).reshape(-1, 2).min(axis=1) > self.activation - self.margin
            far2 = np.tile(np.repeat(far, 2), 2)
        if self.gain != 1.0:  # a velocity damper: a feature closes at most this fraction of its room per step
            h *= self.gain
        if far2 is not None:
            h[far2] = self.INACTIVE
        return G, h

    def _partial_rows(self, state: ServoState, G: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of a frame with missing features: the usable features' rows as in ``rows``, in their own
        slots; a missing feature's rows are inactive (zero, ``INACTIVE``), so the row count stays fixed."""
        m = 2 * self.n
        r = (2 * state.index[:, None] + np.arange(2)).ravel()  # this half's rows of the usable features
        G.fill(0.0)
        h.fill(self.INACTIVE)
        g = self._dtscale[r] * image_jacobian(state)
        G[r] = g
        G[m + r] = -g
        uv = state.pixels.reshape(-1)
        hi = self._hi[r] - uv
        lo = uv - self._lo[r]
        far2 = None
        if self.activation != np.inf:
            far = np.minimum(hi, lo).reshape(-1, 2).min(axis=1) > self.activation - self.margin
            far2 = np.repeat(far, 2)
        if self.gain != 1.0:
            hi *= self.gain
            lo *= self.gain
        if far2 is not None:
            hi[far2] = self.INACTIVE
            lo[far2] = self.INACTIVE
        h[r] = hi
        h[m + r] = lo
        return G, h

    @property
    def expr_names(self) -> list[str]:
        return [f"{self.name}[p{i}.{s}]" for i in range(self.n) for s in ("u", "v")]

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        # Pixels of the predicted normalised coordinates, elementwise: u = fx x + cx, v = fy y + cy.
        import casadi as cs

        g = pred["xy"] * cs.DM(self._scale) + cs.DM(self._c)
        return g, self._lo.copy(), self._hi.copy()


class RetreatLimit(RowConstraint):
    """The mean depth of the target points stays below ``reference + retreat_max_m`` (soft; docs/conventions.md).

    ``reference`` = max(mean start depth, mean goal depth) of the problem. Row (m):
    ``dt·mean_i(a_i)·J u <= reference + retreat_max − mean Z`` with
    ``a_i = (0, 0, −1, −Z_i y_i, Z_i x_i, 0)`` (``Ż_i = a_i·ξ``). The means run over the usable
    features of the frame (``state.depth``, ``state.xy``: all of them unless some are missing).
    """

    name = "retreat"
    soft = True
    slack_unit = 1e-3
    reads: ClassVar[frozenset[str]] = frozenset({"depth"})

    def __init__(self, reference_m: float, retreat_max_m: float, nv: int, gain: float = 1.0) -> None:
        if not np.isfinite(retreat_max_m) or retreat_max_m < 0:
            raise ValueError(f"RetreatLimit: retreat_max_m must be finite and >= 0, got {retreat_max_m!r}")
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"RetreatLimit: gain must be in (0, 1], got {gain!r}")
        self.gain = float(gain)
        self.reference, self.retreat_max, self.nv = float(reference_m), float(retreat_max_m), int(nv)
        self.bound = self.reference + self.retreat_max
        self._a = np.zeros(6)

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> RetreatLimit:
        return cls(problem.retreat_reference_m, problem.limits.retreat_max_m, problem.controller_robot.nv,
                   **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        return bool(np.isfinite(problem.limits.retreat_max_m))

    @property
    def row_names(self) -> list[str]:
        return [self.name]

    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        Z = state.depth
        n = Z.shape[0]
        zxy = Z @ state.xy  # (sum Z x, sum Z y)
        s = dt / n
        G, h = out if out is not None else (np.empty((1, self.nv)), np.empty(1))
        # dt·mean(Ż) per unit twist: (0, 0, −dt, −dt·mean(Z y), dt·mean(Z x), 0); then through J.
        a = self._a
        a[2] = -dt
        a[3] = -s * float(zxy[1])
        a[4] = s * float(zxy[0])
        np.dot(a, state.J, out=G[0])
        h[0] = self.gain * (self.bound - float(Z.sum()) / n)
        return G, h

    @property
    def expr_names(self) -> list[str]:
        return [self.name]

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        import casadi as cs  # only the MPC needs it

        d = pred["depth"]
        g = cs.sum1(d) / d.shape[0]
        return g, np.array([-np.inf]), np.array([self.bound])
