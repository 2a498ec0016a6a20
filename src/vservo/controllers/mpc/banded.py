"""The condensed QP solved through the horizon's structure: a banded Hessian and a dual active set.

For the arm and local models, block (k, j) of the features' Jacobian is one matrix ``Js_k`` for every
j <= k: with the stage blocks ``H_k = Js_kᵀ W_k Js_k``, the condensed Hessian is ``H = Cᵀ blockdiag(H_k) C
+ r I``, C the cumulative sum over the stages (``C_kj = I`` for j <= k). Through ``y = C x`` (the inputs
summed up to each stage) it becomes block tridiagonal: ``H x = b  <=>  (blockdiag(H_k) + r ΔᵀΔ) y = Δᵀ b``,
``x = Δ y``, with Δ = C⁻¹ the stage difference.
That matrix is banded (half bandwidth 2 nv − 1), so factorising it costs O(N nv³) and each solve
O(N nv²), where the dense Cholesky of H costs O(N³ nv³).

For the arm model the rows stay in stage form too (:class:`CondensedRows`): stage row k reads one block on
every input before stage k and another on input k, so their products and single rows cost O(N), and the
dense N m × N nv matrix is written only when the dense solver takes over.

:func:`solve_dual_active_set` is Goldfarb and Idnani's dual active-set method (Math. Programming 27,
1983) on that factorisation: it starts from the unconstrained minimiser, adds the most violated
constraint at a time and drops those whose multiplier would turn negative, so a step with no active
constraint costs one banded solve and one product of the rows. The active set is small in an MPC
step (none in 96 % of the panda bench's steps), which keeps its Schur complement tiny. It raises
:class:`~vservo.qpsolve.QPInfeasible` when the rows cannot all hold, and :class:`StructuredFallback`
when it cannot proceed reliably (iteration or active-set cap, an ill-conditioned Schur complement),
where the caller takes the dense solver.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
from scipy.linalg import lapack

from ...errors import SolverError
from ...qpsolve import QP, QPInfeasible, QPSolution

SOLVER_NAME = "banded-dual-active-set"
MAX_ITER = 60  # iterations of one solve before it hands over to the dense solver
MAX_ACTIVE = 120  # active constraints beyond which it hands over (3 rows a stage at N = 40: the image line keeps
# the retreat row active at every stage; warm-started, 40 of them cost 0.4 ms at N = 40, measured)
_FINITE = 1e19  # a bound at or beyond this is absent (as in qpsolve)


class StructuredFallback(SolverError):
    """The banded solver stopped without an answer it can vouch for; the dense solver takes over."""

    def __init__(self, reason: str) -> None:
        super().__init__(SOLVER_NAME, reason)


@functools.lru_cache(maxsize=32)
def _band_layout(N: int, nv: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Where the upper triangles of N diagonal blocks (nv, nv) go in LAPACK's upper band storage (2 nv, N nv),
    half bandwidth u = 2 nv − 1, entry (i, j) at [u + i − j, j]: flat indices into the band storage and into
    the (N, nv, nv) blocks; and the first column of the last block."""
    u = 2 * nv - 1
    n = N * nv
    a, b = np.triu_indices(nv)
    k = np.repeat(np.arange(N), a.size)
    a, b = np.tile(a, N), np.tile(b, N)
    place = (u + a - b) * n + k * nv + b
    take = (k * nv + a) * nv + b
    return place, take, n - nv


class BandedHessian:
    """``H = Cᵀ blockdiag(H_k) C + r I`` (module docstring), factorised through ``y = C x``."""

    def __init__(self, Hk: np.ndarray, r: float) -> None:
        N, nv, _ = Hk.shape
        self.N, self.nv, self.n = N, nv, N * nv
        place, take, last = _band_layout(N, nv)
        ab = np.zeros((2 * nv, self.n))  # LAPACK's upper band storage, half bandwidth 2 nv − 1
        ab.reshape(-1)[place] = Hk.reshape(-1)[take]
        ab[-1] += 2.0 * r  # r ΔᵀΔ: 2r I on the diagonal blocks, r I on the last one ...
        ab[-1, last:] -= r
        if N > 1:  # ... and −r I between neighbouring stages
            ab[nv - 1, nv:] = -r
        self._chol, info = lapack.dpbtrf(ab, lower=0, overwrite_ab=1)
        if info != 0:
            raise StructuredFallback(f"the banded Hessian is not positive definite (dpbtrf info {info})")

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``H⁻¹ b`` for b (n,) or (n, k)."""
        N, nv = self.N, self.nv
        B = b.reshape(N, nv, -1)
        rhs = B.copy()
        rhs[:-1] -= B[1:]  # Δᵀ b: b_k − b_(k+1)
        y, info = lapack.dpbtrs(self._chol, rhs.reshape(self.n, -1), lower=0, overwrite_b=1)
        if info != 0:
            raise StructuredFallback(f"the banded solve failed (dpbtrs info {info})")
        y = y.reshape(N, nv, -1)
        x = y.copy()
        x[1:] -= y[:-1]  # Δ y: y_k − y_(k−1)
        return x.reshape(b.shape)


def damp_stages(x: np.ndarray, tau: float, cols: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Stage-major rows x (N, m, …) with the rows ``cols`` of every stage k >= 1 replaced by
    ``(1 + τ) x_k − τ x_(k−1)`` (the soft rows' velocity damper); a copy, or written into ``out``."""
    damped = (1.0 + tau) * x[1:, cols] - tau * x[:-1, cols]
    if out is None:
        out = x.copy()
    else:
        out[...] = x
    out[1:, cols] = damped
    return out


class CondensedRows:
    """The hard QP's rows, kept in stage form: products, single rows and row norms in O(N m nv), the dense
    matrix only on demand (:meth:`dense`).

    The condensed stage rows of identity dynamics: row k reads ``below_k`` (N, m, nv) on every input before
    stage k and ``diag_k`` on input k, from the stage form ``g_k + Cb_k δq_k + Dg_k δu_k`` (``Cb = Tp ∂g/∂q``).
    With a velocity damper (``SqpSolver``'s ``SoftDamper``: ``tau``, damped row indices ``cols``) the damped rows
    are ``(1 + τ) g_k − τ g_(k−1)`` from the second stage on, which also read ``−τ Dg_(k−1)`` on input k − 1.
    Below them, ``extra`` rows (the rate rows, dense: they are constant)."""

    def __init__(self, g: np.ndarray, Cb: np.ndarray, Dg: np.ndarray, damper: tuple[float, np.ndarray] | None,
                 extra: np.ndarray) -> None:
        N, m, nv = Dg.shape
        self.N, self.m, self.nv = N, m, nv
        G = g.reshape(N, m)
        below, diag = Cb, Cb + Dg
        self.corr: np.ndarray | None = None  # (N − 1, len(cols), nv) on input k − 1 of the damped rows k >= 1
        self.cols = np.zeros(0, dtype=int)
        if damper is not None and N > 1:
            t, c = damper
            self.cols = np.asarray(c, dtype=int)
            G, below = damp_stages(G, t, c), damp_stages(Cb, t, c)
            diag[1:, c] *= 1.0 + t
            self.corr = -t * Dg[:-1][:, c]
            self._damped_row = np.full(m, -1)
            self._damped_row[c] = np.arange(c.size)
        self.g = G.reshape(-1)
        self.below, self.diag, self.extra = below, diag, extra
        self.shape = (N * m + extra.shape[0], N * nv)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """The rows times x (N nv,)."""
        X = x.reshape(self.N, self.nv)
        before = np.zeros_like(X)
        np.cumsum(X[:-1], axis=0, out=before[1:])  # Σ_{j<k} x_j
        out = np.einsum("kai,ki->ka", self.below, before) + np.einsum("kai,ki->ka", self.diag, X)
        if self.corr is not None:
            out[1:, self.cols] += np.einsum("kai,ki->ka", self.corr, X[:-1])
        return np.concatenate([out.reshape(-1), self.extra @ x])

    def row(self, i: int) -> np.ndarray:
        """Row i as a dense vector (N nv,)."""
        N, m, nv = self.N, self.m, self.nv
        if i >= N * m:
            return self.extra[i - N * m]
        k, a = divmod(i, m)
        r = np.zeros((N, nv))
        r[:k] = self.below[k, a]
        r[k] = self.diag[k, a]
        if self.corr is not None and k >= 1 and self._damped_row[a] >= 0:
            r[k - 1] += self.corr[k - 1, self._damped_row[a]]
        return r.reshape(-1)

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` (k,) as a dense (k, N nv) matrix (:meth:`row` for many at once)."""
        N, m, nv = self.N, self.m, self.nv
        idx = np.asarray(idx, dtype=int)
        out = np.zeros((idx.size, N, nv))
        stage = idx < N * m
        j = np.flatnonzero(stage)
        if j.size:
            k, a = np.divmod(idx[j], m)
            out[j] = self.below[k, a][:, None, :] * (np.arange(N)[None, :, None] < k[:, None, None])
            out[j, k] = self.diag[k, a]
            if self.corr is not None:
                d = (k >= 1) & (self._damped_row[a] >= 0)
                out[j[d], k[d] - 1] += self.corr[k[d] - 1, self._damped_row[a[d]]]
        dense = out.reshape(idx.size, N * nv)
        if not stage.all():
            dense[~stage] = self.extra[idx[~stage] - N * m]
        return dense

    def norms(self) -> np.ndarray:
        """The Euclidean norm of every row."""
        b2 = np.einsum("kai,kai->ka", self.below, self.below)
        sq = np.arange(self.N)[:, None] * b2 + np.einsum("kai,kai->ka", self.diag, self.diag)
        if self.corr is not None:  # block k − 1 of a damped row is below_k + corr, not below_k
            bc = self.below[1:][:, self.cols] + self.corr
            sq[1:, self.cols] += np.einsum("kai,kai->ka", bc, bc) - b2[1:, self.cols]
        return np.sqrt(np.concatenate([sq.reshape(-1), np.einsum("ij,ij->i", self.extra, self.extra)]))

    def dense(self, out: np.ndarray) -> np.ndarray:
        """Write the stage rows' dense matrix (N m, N nv) into ``out`` (the extra rows are not written)."""
        N, m, nv = self.N, self.m, self.nv
        lower, on_diag = _condensed_layout(N, m, nv)
        np.multiply(self.below[:, :, None, :], lower, out=out.reshape(N, m, N, nv))
        flat = out.reshape(-1)
        flat[on_diag] = self.diag.reshape(-1)
        if self.corr is not None:
            flat[_below_diagonal(N, m, nv, tuple(int(c) for c in self.cols))] += self.corr.reshape(-1)
        return out


class DenseRows:
    """:class:`CondensedRows`' interface over a dense row matrix."""

    def __init__(self, A: np.ndarray) -> None:
        self.A, self.shape = A, A.shape

    def matvec(self, x: np.ndarray) -> np.ndarray:
        return self.A @ x

    def row(self, i: int) -> np.ndarray:
        return self.A[i]

    def rows(self, idx: np.ndarray) -> np.ndarray:
        return self.A[np.asarray(idx, dtype=int)]

    def norms(self) -> np.ndarray:
        return np.sqrt(np.einsum("ij,ij->i", self.A, self.A))


@functools.lru_cache(maxsize=16)
def _condensed_layout(N: int, m: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """The mask (N, 1, N, 1) of the blocks below the diagonal, and the flat indices of the diagonal blocks
    (k, :, k, :) of an (N, m, N, nv) array, in the order of a (N, m, nv) array."""
    lower = np.tril(np.ones((N, N)), -1)[:, None, :, None]
    k, i, j = np.meshgrid(np.arange(N), np.arange(m), np.arange(nv), indexing="ij")
    return lower, np.ravel_multi_index((k, i, k, j), (N, m, N, nv)).reshape(-1)


@functools.lru_cache(maxsize=16)
def _below_diagonal(N: int, m: int, nv: int, cols: tuple[int, ...]) -> np.ndarray:
    """Flat indices of the blocks (k, cols, k − 1, :) of an (N, m, N, nv) array, k >= 1, in the order of
    a (N − 1, len(cols), nv) array."""
    k, c, j = np.meshgrid(np.arange(1, N), np.asarray(cols, dtype=int), np.arange(nv), indexing="ij")
    return np.ravel_multi_index((k, c, k - 1, j), (N, m, N, nv)).reshape(-1)


def _slot(c: tuple[int, int, int], m: int, n: int) -> int:
    """A constraint's place among the violations [rows low, rows high, x low, x high]."""
    kind, i, sgn = c
    return (i if sgn > 0 else m + i) if kind == 0 else 2 * m + (i if sgn > 0 else n + i)


Constraint = tuple[int, int, int]  # (kind, index, sign): kind 0 a row, 1 a variable; sign +1 its lower side, −1 upper


def active_constraints(sol: QPSolution) -> list[Constraint]:
    """The constraints with a nonzero multiplier at ``sol`` (QPSolution's signs: + at an upper bound), as
    :func:`solve_dual_active_set` names them: its ``warm`` start for the next QP of the same layout."""
    if sol.lam_rows is None or sol.lam_box is None:
        return []
    out: list[Constraint] = []
    for kind, lam in ((0, sol.lam_rows), (1, sol.lam_box)):
        for i in np.flatnonzero(lam):
            out.append((kind, int(i), -1 if lam[i] > 0 else 1))
    return out


def solve_dual_active_set(qp: QP, H: BandedHessian, max_iter: int = MAX_ITER, max_active: int = MAX_ACTIVE,
                          tol: float = 1e-10, rows: CondensedRows | DenseRows | None = None,
                          warm: list[Constraint] | None = None) -> QPSolution:
    """The QP (``qp.H`` unused: ``H`` is its Hessian) by Goldfarb–Idnani's dual method (module docstring).

    Constraints are read as ``s_i = ±(row or variable) − bound >= 0``; ``tol (1 + |bound|)`` is the violation
    accepted at the end. The duals follow :class:`~vservo.qpsolve.QPSolution`'s sign convention. More than
    ``max_iter`` iterations or ``max_active`` active constraints hand over (:class:`StructuredFallback`): the
    Schur complement is dense in the active set, and a dense solver is faster there. ``rows``: the QP's rows
    as an operator (``qp.A`` unused then).

    ``warm``: a guess of the active set (the last QP's, :func:`active_constraints`). The method may start from
    any active set whose equality-constrained minimiser has nonnegative multipliers; the guess is cut down to
    one (the most negative multiplier dropped at a time), so that a plan whose rows stay active from step to
    step (the retreat at every stage along the image line: 40 and more) costs one Schur complement instead of
    one iteration per constraint. A guess with dependent normals is dropped whole (a cold start)."""
    n = qp.f.size
    ops = DenseRows(qp.A) if rows is None else rows
    m = ops.shape[0]
    # Violations are scaled by tol (1 + |bound|); an absent bound (beyond ±_FINITE) never counts.
    bounds = np.concatenate([qp.lo, qp.hi, qp.lb, qp.ub])
    absent = np.abs(bounds) >= _FINITE
    inv_tol = 1.0 / (tol * (1.0 + np.abs(bounds)))
    inv_tol[absent] = 0.0
    clean = np.where(absent, 0.0, bounds)
    lo_b, hi_b, lb_b, ub_b = clean[:m], clean[m:2 * m], clean[2 * m:2 * m + n], clean[2 * m + n:]
    inv_norm: np.ndarray | None = None  # 1 / |normal| per violation slot, once a constraint is violated
    was_active = np.zeros(bounds.size, dtype=bool)  # the active set, in the layout of the violations

    # A constraint is (kind, index, sign): kind 0 a row, 1 a variable; sign +1 its lower side, −1 its upper.
    def normal(c: tuple[int, int, int]) -> np.ndarray:
        kind, i, sgn = c
        if kind == 0:
            return sgn * ops.row(i)
        e = np.zeros(n)
        e[i] = float(sgn)
        return e

    def bound(c: tuple[int, int, int]) -> float:
        """The right side b of the constraint read as ``normal(c)·x >= b``."""
        kind, i, sgn = c
        if sgn > 0:
            return float(qp.lo[i] if kind == 0 else qp.lb[i])
        return -float(qp.hi[i] if kind == 0 else qp.ub[i])

    x = H.solve(-qp.f)
    active: list[tuple[int, int, int]] = []
    lam = np.zeros(0)  # their multipliers (>= 0)
    NW, HNW = np.zeros((0, n)), np.zeros((0, n))  # their normals n_i and H⁻¹ n_i, one per row
    L: np.ndarray | None = None  # Cholesky factor of NW H⁻¹ NWᵀ, None once the active set changes
    if warm:
        start = _warm_start(warm, x, ops, H, bound, m, n, absent, max_active)
        if start is not None:
            x, active, lam, NW, HNW = start
            for c in active:
                was_active[_slot(c, m, n)] = True
    it = 0
    while True:
        # The most violated constraint, relative to its tolerance: over [rows low, rows high, x low, x high].
        Ax = ops.matvec(x) if m else np.zeros(0)
        v = np.concatenate([lo_b - Ax, Ax - hi_b, lb_b - x, x - ub_b])
        violated = v * inv_tol > 1.0
        violated[was_active] = False
        p = None
        if violated.any():  # the farthest from its bound, as a distance (violation / |normal|)
            if inv_norm is None:
                row_norm = ops.norms() if m else np.zeros(0)
                inv_norm = 1.0 / np.maximum(np.concatenate([row_norm, row_norm, np.ones(2 * n)]), 1e-300)
            score = np.full(v.size, -np.inf)  # only where violated: a row of zero normal has 1e300 (the view
            score[violated] = v[violated] * inv_norm[violated]  # angle's cosine at its extremum) and overflows
            i = int(np.argmax(score))
            side, j = divmod(i, m) if i < 2 * m else divmod(i - 2 * m, n)
            p = (0 if i < 2 * m else 1, j, 1 if side == 0 else -1)
        if p is None:
            break
        n_p, b_p = normal(p), bound(p)
        Hn_p = H.solve(n_p)  # fixed while p is being added
        lam_p = 0.0
        while True:  # partial steps until p is met (then it joins the active set)
            it += 1
            if it > max_iter:
                raise StructuredFallback(f"no convergence in {max_iter} iterations")
            if len(active) > max_active:
                raise StructuredFallback(f"more than {max_active} active constraints")
            if active:
                if L is None:  # the active set changed: its Schur complement anew (k is small)
                    S = NW @ HNW.T  # symmetric positive definite while the active normals are independent
                    try:
                        L = np.linalg.cholesky(0.5 * (S + S.T))
                    except np.linalg.LinAlgError as exc:
                        raise StructuredFallback("singular active set") from exc
                    d = np.diag(L)
                    if d.min() <= 1e-6 * d.max():  # condition number of S above 1e12
                        raise StructuredFallback("ill-conditioned active set")
                r = np.linalg.solve(L.T, np.linalg.solve(L, NW @ Hn_p))
                z = Hn_p - HNW.T @ r
                # dual step: the first active multiplier to reach zero
                ratio = np.where(r > 1e-14, lam / np.where(r > 1e-14, r, 1.0), np.inf)
                drop = int(np.argmin(ratio))
                t1 = float(ratio[drop])
                if not np.isfinite(t1):
                    drop = -1
            else:
                r, z, t1, drop = np.zeros(0), Hn_p, np.inf, -1
            nz = float(n_p @ z)
            if nz <= 1e-10 * float(n_p @ Hn_p):  # p depends on the active normals: a pure dual step
                if drop < 0:
                    raise QPInfeasible(SOLVER_NAME, "a violated constraint depends on active ones")
                full, t = False, t1
            else:
                t2 = (b_p - float(n_p @ x)) / nz  # the primal step that meets p
                full = t2 <= t1
                t = t2 if full else t1
                x = x + t * z
            lam = lam - t * r
            lam_p += t
            L = None
            if not full:  # an active multiplier reached zero first: drop that constraint, go on towards p
                was_active[_slot(active.pop(drop), m, n)] = False
                lam, NW, HNW = np.delete(lam, drop), np.delete(NW, drop, axis=0), np.delete(HNW, drop, axis=0)
                continue
            active.append(p)
            was_active[_slot(p, m, n)] = True
            lam, NW, HNW = np.append(lam, lam_p), np.vstack([NW, n_p]), np.vstack([HNW, Hn_p])
            break
    lam_rows, lam_box = np.zeros(m), np.zeros(n)
    for (kind, i, sgn), lj in zip(active, lam, strict=True):
        (lam_rows if kind == 0 else lam_box)[i] = -sgn * lj  # + at an upper bound, − at a lower one
    return QPSolution(x, lam_box, lam_rows)


def _warm_start(warm: list[Constraint], x0: np.ndarray, ops: CondensedRows | DenseRows, H: BandedHessian,
                bound: Callable[[Constraint], float], m: int, n: int, absent: np.ndarray, max_active: int
                ) -> tuple[np.ndarray, list[Constraint], np.ndarray, np.ndarray, np.ndarray] | None:
    """(x, active, multipliers, normals, H⁻¹ normals) of the largest part of ``warm`` found by dropping the most
    negative multiplier at a time whose equality-constrained minimiser (from the unconstrained ``x0``) is dual
    feasible; None when nothing of it is usable (dependent normals, nothing left)."""
    cons = [c for c in dict.fromkeys(warm) if c[1] < (m if c[0] == 0 else n) and not absent[_slot(c, m, n)]]
    if not cons or len(cons) > max_active:
        return None
    kinds = np.array([c[0] for c in cons])
    idx = np.array([c[1] for c in cons])
    sgn = np.array([c[2] for c in cons], dtype=float)
    NW = np.zeros((len(cons), n))
    on_rows = kinds == 0
    if on_rows.any():
        NW[on_rows] = ops.rows(idx[on_rows])
    NW[np.flatnonzero(~on_rows), idx[~on_rows]] = 1.0
    NW *= sgn[:, None]
    HNW = H.solve(NW.T).T
    b = np.array([bound(c) for c in cons])
    keep = np.arange(len(cons))
    while keep.size:
        S = NW[keep] @ HNW[keep].T
        try:
            Lc = np.linalg.cholesky(0.5 * (S + S.T))
        except np.linalg.LinAlgError:
            return None
        d = np.diag(Lc)
        if d.min() <= 1e-6 * d.max():  # dependent normals: the Schur complement is ill-conditioned
            return None
        lam = np.linalg.solve(Lc.T, np.linalg.solve(Lc, b[keep] - NW[keep] @ x0))
        worst = int(np.argmin(lam))
        if lam[worst] >= 0.0:
            x = x0 + HNW[keep].T @ lam
            return x, [cons[i] for i in keep], lam, NW[keep], HNW[keep]
        keep = np.delete(keep, worst)
    return None
