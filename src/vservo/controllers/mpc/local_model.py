"""The MPC's local prediction model: the step's interaction matrix (and camera Jacobian) frozen over the
horizon, ``s_{k+1} = s_k + Tp L J u_k``, ``Z_{k+1} = Z_k + Tp Ż(u_k)``, for the arm and the free camera
(``models.py`` holds the global models and what every model shares)."""

from __future__ import annotations

from typing import Any

import casadi as cs
import numpy as np

from ...constraints import image_jacobian
from ...mpc_codegen import CompiledFunction, load_or_compile, structure_key
from ...state import ServoState
from .models import Prediction, PredictionModel, _outputs

__all__ = ["Local"]


class Local(PredictionModel):
    """Arm or free camera, local model: the step's L J (and depth rates) frozen over the horizon."""

    kind = "local"

    @property
    def _o(self) -> int:
        return 0 if self.robot.is_free else self.nq

    @property
    def n_model_params(self) -> int:
        n, nv = self.n, self.nv
        return self._o + 2 * n + n + 2 * n * nv + n * nv

    def model_params(self, state: ServoState, history: np.ndarray | None = None) -> np.ndarray:
        xy, Z = state.xy, state.depth
        B = image_jacobian(state)  # (2n, nv)
        x, y = xy[:, 0], xy[:, 1]
        D6 = np.zeros((self.n, 6))  # Z' = -v_z - Z (w_x y - w_y x)
        D6[:, 2] = -1.0
        D6[:, 3] = -Z * y
        D6[:, 4] = Z * x
        D = D6 @ state.J
        xy = xy.ravel()
        if history is not None and history.size:  # the frozen model's motion since the image
            moved = self.dt * history.sum(axis=0)
            xy, Z = xy + B @ moved, Z + D @ moved
        head = [] if self.robot.is_free else [state.q]
        return np.concatenate([*head, xy, Z, B.ravel(order="F"), D.ravel(order="F")])

    def features(self, P: np.ndarray) -> np.ndarray:
        return np.array(P[self._o:self._o + 2 * self.n])

    def _split(self, P: Any) -> tuple[Any, Any, Any, Any]:
        """(xy0, Z0, B (2n, nv), D (n, nv)) of a parameter vector, numeric (numpy) or symbolic."""
        n, nv, o = self.n, self.nv, self._o
        xy0, Z0 = P[o:o + 2 * n], P[o + 2 * n:o + 3 * n]
        Bf, Df = P[o + 3 * n:o + 3 * n + 2 * n * nv], P[o + 3 * n + 2 * n * nv:self.n_model_params]
        if isinstance(P, np.ndarray):
            return xy0, Z0, Bf.reshape(nv, 2 * n).T, Df.reshape(nv, n).T
        return xy0, Z0, cs.reshape(Bf, 2 * n, nv), cs.reshape(Df, n, nv)

    def build(self, compile: bool) -> CompiledFunction:
        # Linear prediction: only the stage rows need CasADi (their Jacobians wrt q, u, xy, Z), mapped
        # over the horizon; numpy chains them with the frozen L J.
        n, N, nq, nv = self.n, self.N, self.nq, self.nv
        q, u = cs.SX.sym("q", nq), cs.SX.sym("u", nv)
        xy, Z = cs.SX.sym("xy", 2 * n), cs.SX.sym("Z", n)
        nc = self.rows.nc
        c = cs.SX.sym("c", nc)
        g = self.rows.stage(q, u, xy, Z, c)
        base = cs.Function("mpc_local_stage", [q, u, xy, Z, c], [g])
        key = structure_key({**self.structure_parts(), "form": "local", "f": base.serialize()})

        def builder() -> cs.Function:
            outs = [g, cs.jacobian(g, q), cs.jacobian(g, u), cs.jacobian(g, xy), cs.jacobian(g, Z)]
            f = cs.Function("mpc_local_jac", [q, u, xy, Z, c], [cs.densify(e) for e in outs])
            fm = f.map(N, "serial")
            ins = [cs.MX.sym(nm, d, N) for nm, d in (("Q", nq), ("U", nv), ("XY", 2 * n), ("Z", n), ("C", nc))]
            return cs.Function("mpc_local_map", ins, _outputs(fm(*ins)))

        self.compiled = load_or_compile("mpc_local_map", key, builder, compile=compile)
        return self.compiled

    def evaluate(self, U: np.ndarray, P: np.ndarray) -> Prediction:
        return self.evaluate_blocks(U, P)[0]

    def evaluate_blocks(self, U: np.ndarray, P: np.ndarray) -> tuple[Prediction, np.ndarray | None]:
        n, N, nq, nv, m = self.n, self.N, self.nq, self.nv, self.m
        free = self.robot.is_free
        cum = self.Tp * np.cumsum(U, axis=0)  # (N, nv)
        xy0, Z0, B, D = self._split(P)
        xy = xy0[None, :] + cum @ B.T
        Zs = Z0[None, :] + cum @ D.T
        Q = np.zeros((N, nq)) if free else P[:nq][None, :] + cum
        out = self._call(Q, U, xy, Zs, self.stage_params(P))
        g = out[0].reshape(-1)
        Gq = out[1].T.reshape(m, N, nq).transpose(1, 0, 2)
        Gu = out[2].T.reshape(m, N, nv).transpose(1, 0, 2)
        Gx = out[3].T.reshape(m, N, 2 * n).transpose(1, 0, 2)
        GZ = out[4].T.reshape(m, N, n).transpose(1, 0, 2)
        Geff = self.Tp * (Gx @ B + GZ @ D + (0.0 if free else Gq))  # (N, m, nv)
        mask = self.mask[:, None, :, None]
        xy, Js = self._task(xy, np.broadcast_to(self.Tp * B, (N, 2 * n, nv)))
        Jx = (Js[:, :, None, :] * mask).reshape(N * self.ns, N * nv)
        Jg4 = Geff[:, :, None, :] * mask
        idx = np.arange(N)
        Jg4[idx, :, idx, :] += Gu
        return Prediction(xy, Jx, g, Jg4.reshape(N * m, N * nv)), Js

    def horizon_mx(self, U: cs.MX, P: cs.MX) -> tuple[cs.MX, cs.MX]:
        N, nq = self.N, self.nq
        xy0, Z0, B, D = self._split(P)
        cum = self.Tp * (U @ self._cumsum_matrix())
        xs = cs.repmat(xy0, 1, N) + B @ cum
        Zs = cs.repmat(Z0, 1, N) + D @ cum
        q, u = cs.SX.sym("q", nq), cs.SX.sym("u", self.nv)
        xy, Z = cs.SX.sym("xy", 2 * self.n), cs.SX.sym("Z", self.n)
        c, C = cs.SX.sym("c", self.rows.nc), self._stage_params_mx(P)
        if self.robot.is_free:
            F = cs.Function("mpc_nlp_local", [u, xy, Z, c], [self.rows.stage(cs.SX.zeros(nq), u, xy, Z, c)])
            return xs, F.map(N)(U, xs, Zs, C)
        F = cs.Function("mpc_nlp_local", [q, u, xy, Z, c], [self.rows.stage(q, u, xy, Z, c)])
        return xs, F.map(N)(cs.repmat(P[:nq], 1, N) + cum, U, xs, Zs, C)
