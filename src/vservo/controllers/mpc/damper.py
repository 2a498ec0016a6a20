"""The MPC's soft stage rows as velocity dampers (the SQP's and the nlpsol paths' alike).

Under acceleration rows a bound met at each stage alone can be reached at a speed the robot cannot brake
from within the next horizons; damped, a feature or the mean depth approaches its bound at most at
room / damper_time_s (the ``qp``'s damper over one control period).
"""

from __future__ import annotations

from typing import Any

import casadi as cs
import numpy as np
from scipy import sparse

from .banded import damp_stages
from .models import PredictionModel
from .rates import InputRates

__all__ = ["SoftDamper"]


class SoftDamper:
    """The soft stage rows as velocity dampers: from the second stage on, row k (of a damped row) becomes
    ``g_k + τ (g_k − g_{k-1})`` under the same bounds, τ = damper_time / Tp. Towards a bound b, the room
    ``b − g`` then shrinks by at most the factor ``τ / (1 + τ)`` per stage (the rate of approach at most
    room / damper_time, which the acceleration limit can always brake from); moving away it is weaker than
    ``g_k <= b``, and implies it wherever ``g_{k-1}`` is within the bound (``g_1`` keeps the plain row)."""

    def __init__(self, N: int, m: int, damped: np.ndarray, tau: float) -> None:
        self.N, self.m, self.tau = N, m, float(tau)
        self.damped = np.asarray(damped, dtype=bool)
        self.cols = np.flatnonzero(self.damped)

    @classmethod
    def make(cls, model: PredictionModel, rates: InputRates | None, params: dict[str, Any]) -> SoftDamper | None:
        """The damper of an MPC: with acceleration rows, ``damper_time_s > 0``, soft rows and N > 1; else None."""
        damper_time = float(params.get("damper_time_s", 0.0) or 0.0)
        rows = model.rows
        if rates is None or not rates.rows or not rates.brakes or damper_time <= 0 or model.N < 2 \
                or not rows.soft_cons:
            return None
        return cls(model.N, rows.m, rows.slack_col >= 0, damper_time / model.Tp)

    def apply(self, g: np.ndarray, Jg: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The damped rows (N m,) and their Jacobian (N m, ·) from the plain ones (new arrays, or the Jacobian
        written into ``out``, the shape of Jg)."""
        N, m, t, c = self.N, self.m, self.tau, self.cols
        G = damp_stages(g.reshape(N, m), t, c)
        J = damp_stages(Jg.reshape(N, m, -1), t, c, None if out is None else out.reshape(N, m, -1))
        return G.reshape(-1), J.reshape(N * m, -1)

    def matrix(self) -> sparse.csr_matrix:
        """The damper as a sparse matrix (N m, N m) on the stacked stage rows."""
        N, m, t = self.N, self.m, self.tau
        diag = np.ones(N * m)
        rows, cols = [], []
        for k in range(1, N):
            rows.append(k * m + self.cols)
            cols.append((k - 1) * m + self.cols)
            diag[k * m + self.cols] = 1.0 + t
        r, c = (np.concatenate(rows), np.concatenate(cols)) if rows else (np.zeros(0, int), np.zeros(0, int))
        idx = np.arange(N * m)
        return sparse.csr_matrix((np.concatenate([diag, np.full(r.size, -t)]),
                                  (np.concatenate([idx, r]), np.concatenate([idx, c]))), shape=(N * m, N * m))

    def row_scale(self) -> np.ndarray:
        """(N m,): 1 + τ on the damped rows from the second stage on, 1 elsewhere (their factor on g_k)."""
        out = np.ones((self.N, self.m))
        out[1:, self.cols] = 1.0 + self.tau
        return out.reshape(-1)

    def apply_mx(self, gs: cs.MX) -> cs.MX:
        """The same on a symbolic horizon of rows (m, N), one column per stage."""
        prev = cs.horzcat(gs[:, 0], gs[:, :-1])
        return gs + self.tau * cs.repmat(cs.DM(self.damped.astype(float)), 1, self.N) * (gs - prev)
