"""Bounds on the change of the input over the horizon: acceleration (Δu) and jerk (Δ²u) rows.

With ``u_{-1}``, ``u_{-2}`` the commands sent at the two previous control steps, the rows over
``U = (u_0 … u_{N-1})`` are, per component j with a finite limit::

    |u_0 − u_{-1}| <= a_j dt            |u_k − u_{k-1}| <= a_j Tp            (k = 1 … N−1)
    |u_0 − 2u_{-1} + u_{-2}| <= j_j dt²  |u_k − 2u_{k-1} + u_{k-2}| <= j_j Tp²  (k = 1 … N−1)

(the first stage changes over one control period, the later ones over one prediction period). They
are linear and constant in U, so they enter the QP as fixed rows ``D U`` whose bounds move with the
commands sent.
"""

from __future__ import annotations

import numpy as np


class InputRates:
    """The acceleration and jerk rows of one MPC (module docstring); ``rows == 0`` when nothing is bounded."""

    def __init__(self, horizon: int, nv: int, dt: float, Tp: float, acceleration: np.ndarray, jerk: np.ndarray,
                 labels: list[str]) -> None:
        N = horizon
        acc = np.broadcast_to(np.asarray(acceleration, dtype=float), (nv,))
        jerk = np.broadcast_to(np.asarray(jerk, dtype=float), (nv,))
        D, lim, names = [], [], []
        # Per row: coefficients on U, and on (u_{-1}, u_{-2}) of its component (moved into the bounds).
        self._c1, self._c2, self._comp = [], [], []
        for kind, lims, order in (("acceleration", acc, 1), ("jerk", jerk, 2)):
            for j in np.flatnonzero(np.isfinite(lims) & (lims > 0)):
                for k in range(N):
                    row = np.zeros(N * nv)
                    c = [1.0, -1.0] if order == 1 else [1.0, -2.0, 1.0]
                    c1 = c2 = 0.0
                    for i, ci in enumerate(c):  # term i is u_{k-i}
                        if k - i >= 0:
                            row[(k - i) * nv + j] = ci
                        elif k - i == -1:
                            c1 = ci
                        else:
                            c2 = ci
                    D.append(row)
                    step = dt if k == 0 else Tp
                    lim.append(lims[j] * step ** order)
                    names.append(f"{kind}[{labels[j]}]@{k + 1}")
                    self._c1.append(c1)
                    self._c2.append(c2)
                    self._comp.append(j)
        self.D = np.array(D) if D else np.zeros((0, N * nv))
        self.limit = np.array(lim)
        self.names = names
        self.rows = len(names)
        self._c1a, self._c2a = np.array(self._c1), np.array(self._c2)
        self._idx = np.array(self._comp, dtype=int)

    def bounds(self, u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of ``D U`` given the previous commands u_{-1} = u1 and u_{-2} = u2."""
        known = self._c1a * u1[self._idx] + self._c2a * u2[self._idx] if self.rows else np.zeros(0)
        return -self.limit - known, self.limit - known
