"""The SQP's QP in stage (multiple-shooting) form: sparse, its size linear in the horizon.

Variables ``z = (δU, δX)``: the input steps of every stage and the state steps they cause, tied by
equality rows ``δx_(k+1) − A_k δx_k − B_k δu_k = 0`` (``δx_0 = 0``). The cost is block diagonal
(the Gauss–Newton blocks ``Cx_kᵀ W Cx_k`` on each state, ``r I`` on the inputs), each stage row
reads one stage's state and input, the rate rows the inputs of neighbouring stages. A sparse
solver (an interior point: piqp, clarabel; or OSQP) then costs O(N) per iteration where the
condensed QP costs O(N³): the condensed Hessian is dense in U, since every feature depends on
every earlier input. A velocity damper on the soft rows (``damper.SoftDamper``, given as its sparse
matrix ``damper`` over the N m stage rows) couples each of them to the stage before.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from ...qpsolve import BIG, QP
from .models import Linearisation


def _block_indices(row0: np.ndarray, col0: np.ndarray, nr: int, nc: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of dense (nr, nc) blocks at the given corners, block-major, row-major inside."""
    r = (row0[:, None, None] + np.arange(nr)[None, :, None]) + np.zeros((1, 1, nc), dtype=int)
    c = (col0[:, None, None] + np.arange(nc)[None, None, :]) + np.zeros((1, nr, 1), dtype=int)
    return r.ravel(), c.ravel()


class SparseForm:
    """Builds the stage-form QP of one SQP iteration (module docstring); the patterns are fixed at set-up."""

    def __init__(self, N: int, nv: int, nx: int, m: int, rate_D: np.ndarray | None,
                 damper: sparse.csr_matrix | None = None) -> None:
        self.N, self.nv, self.nx, self.m = N, nv, nx, m
        self._T = damper
        nU, nX = N * nv, N * nx
        self.nU, self.nz = nU, nU + nX
        k = np.arange(N)
        # Hessian: r on the inputs' diagonal, a dense block per state.
        hr, hc = _block_indices(nU + k * nx, nU + k * nx, nx, nx)
        self._h_rows = np.concatenate([np.arange(nU), hr])
        self._h_cols = np.concatenate([np.arange(nU), hc])
        # Equality rows: +I on δx_k, −A_k on δx_(k−1), −B_k on δu_k.
        er_b, ec_b = _block_indices(k * nx, k * nv, nx, nv)
        er_a, ec_a = _block_indices(k[1:] * nx, nU + (k[1:] - 1) * nx, nx, nx)
        self._e_rows = np.concatenate([np.arange(nX), er_b, er_a])
        self._e_cols = np.concatenate([nU + np.arange(nX), ec_b, ec_a])
        # Stage rows: Cg_k on δx_k, Dg_k on δu_k; then the rate rows on δU.
        gr_x, gc_x = _block_indices(k * m, nU + k * nx, m, nx)
        gr_u, gc_u = _block_indices(k * m, k * nv, m, nv)
        rows, cols = [gr_x, gr_u], [gc_x, gc_u]
        self._rate: tuple[np.ndarray, np.ndarray] | None = None
        n_rate = 0
        if rate_D is not None and rate_D.shape[0]:
            n_rate = rate_D.shape[0]
            Dc = sparse.coo_matrix(rate_D)
            rows.append(N * m + Dc.row)
            cols.append(Dc.col)
            self._rate = (rate_D, Dc.data)
        self._g_rows, self._g_cols = np.concatenate(rows), np.concatenate(cols)
        # The solver sees the variables stage by stage, (δu_0, δx_1, δu_1, δx_2, …): the KKT matrix is then
        # block-banded, which a multistage solver (PIQP's) factorises in O(N); `pos` maps z to that order.
        self.pos = np.concatenate([(k[:, None] * (nv + nx) + np.arange(nv)).ravel(),
                                   (k[:, None] * (nv + nx) + nv + np.arange(nx)).ravel()])
        self._h_rows, self._h_cols = self.pos[self._h_rows], self.pos[self._h_cols]
        self._e_cols, self._g_cols = self.pos[self._e_cols], self.pos[self._g_cols]
        self.n_rows = N * m + n_rate
        if damper is not None:  # the damper on the stage rows, the rate rows as they are
            self._T_full = sparse.block_diag([damper, sparse.identity(n_rate)], format="csr") if n_rate \
                else sparse.csr_matrix(damper)
        self._eye = np.broadcast_to(np.eye(nx).ravel(), (N, nx * nx)).ravel()

    def qp(self, lin: Linearisation, Uf: np.ndarray, ref: np.ndarray, w: float, PT: np.ndarray, r: float,
           lb: np.ndarray, ub: np.ndarray, glo: np.ndarray, ghi: np.ndarray,
           rate_bounds: tuple[np.ndarray, np.ndarray] | None, feature: np.ndarray | None = None) -> QP:
        """The QP in δz = (δU, δX) at inputs Uf (N nv,) towards the reference features ref (N, 2n), its variables
        in the solver's order (:meth:`natural` reads a solution back); ``feature`` (2n,): each feature coordinate's
        weight on the stages before the last (None: 1)."""
        N, nx, nU = self.N, self.nx, self.nU
        Cx = lin.Cx
        res = lin.xy - ref  # (N, 2n)
        Wk = w * (np.eye(Cx.shape[1]) if feature is None else np.diag(feature))
        W = np.broadcast_to(Wk, (N, Cx.shape[1], Cx.shape[1])).copy()
        W[-1] = PT
        WC = W @ Cx  # (N, 2n, nx)
        Hx = np.einsum("kai,kaj->kij", Cx, WC)
        H = sparse.csc_matrix((np.concatenate([np.full(nU, r), Hx.ravel()]), (self._h_rows, self._h_cols)),
                              shape=(self.nz, self.nz))
        f = np.concatenate([r * Uf, np.einsum("kai,ka->ki", WC, res).ravel()])
        minus_a = [] if lin.A is None else [-lin.A[1:].ravel()]
        if lin.A is None:  # identity dynamics: −I on δx_(k−1)
            minus_a = [-self._eye[:(N - 1) * nx * nx]]
        E = sparse.csc_matrix((np.concatenate([np.ones(N * nx), -np.asarray(lin.B).ravel(), *minus_a]),
                               (self._e_rows, self._e_cols)), shape=(N * nx, self.nz))
        data = [lin.Cg.ravel(), lin.Dg.ravel()]
        g = lin.g if self._T is None else self._T @ lin.g
        lo, hi = glo - g, ghi - g
        if self._rate is not None:
            D, d = self._rate
            data.append(d)
            DU = D @ Uf
            assert rate_bounds is not None
            lo = np.concatenate([lo, rate_bounds[0] - DU])
            hi = np.concatenate([hi, rate_bounds[1] - DU])
        A = sparse.csc_matrix((np.concatenate(data), (self._g_rows, self._g_cols)), shape=(self.n_rows, self.nz))
        if self._T is not None:
            A = sparse.csc_matrix(self._T_full @ A)
        nX = self.nz - nU
        # Scaled to a unit mean diagonal: in normalised image units the cost is O(1e-6), far below an
        # interior-point solver's absolute tolerances (the minimiser does not change).
        c = self.nz / max(float(H.diagonal().sum()), 1e-300)
        H, f = H * c, f * c
        return QP(H, self.staged(f), A, lo, hi, self.staged(np.concatenate([lb - Uf, np.full(nX, -BIG)])),
                  self.staged(np.concatenate([ub - Uf, np.full(nX, BIG)])), E, np.zeros(N * nx))

    def staged(self, z: np.ndarray) -> np.ndarray:
        """A vector over z = (δU, δX) in the solver's order, stage by stage (``pos``)."""
        out = np.empty_like(z)
        out[self.pos] = z
        return out

    def natural(self, z: np.ndarray) -> np.ndarray:
        """A vector in the solver's order (a solution, its box duals) back in the order z = (δU, δX)."""
        return z[self.pos]

    def stage_rows(self, lin: Linearisation, z: np.ndarray) -> np.ndarray:
        """The stage rows (N m,) linearised at the step z."""
        N, nv, nx = self.N, self.nv, self.nx
        dU = z[:self.nU].reshape(N, nv)
        dX = z[self.nU:].reshape(N, nx)
        g = lin.g + (np.einsum("kij,kj->ki", lin.Cg, dX) + np.einsum("kij,kj->ki", lin.Dg, dU)).ravel()
        return g if self._T is None else self._T @ g
