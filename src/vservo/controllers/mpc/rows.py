"""The MPC's constraints split for the horizon: boxes on u alone, and the stage rows with their parameters."""

from __future__ import annotations

from typing import Any

import casadi as cs
import numpy as np

from ...constraints import BoxConstraint, Constraint
from ...constraints.joints import JointPositionLimit
from ...errors import ParameterError
from ...robots import Robot

BIG = 1e20  # stands for an infinite bound in the QP (some backends reject inf)


class StageRows:
    """The constraints of one MPC, split: boxes on u alone (simple bounds on every u_k) and stage rows."""

    def __init__(self, controller: str, robot: Robot, constraints: list[Constraint], n: int) -> None:
        self.nv, self.nq, self.n = robot.nv, robot.nq, n
        self.stage_cons: list[Constraint] = []
        self.box_cons: list[BoxConstraint] = []
        self.lb_u = np.full(self.nv, -BIG)
        self.ub_u = np.full(self.nv, BIG)
        q, u = cs.SX.sym("q", self.nq), cs.SX.sym("u", self.nv)
        xy, Z = cs.SX.sym("xy", 2 * n), cs.SX.sym("Z", n)
        # Parameters per stage of the constraints that take some (stage_param_key), stacked.
        self.nc = sum(c.n_stage_params for c in constraints if c.stage_param_key is not None)
        c_sym = cs.SX.sym("c", self.nc)
        names: list[str] = []
        lo_all, hi_all, soft_of, unit = [], [], [], []
        self._c_slices: dict[int, slice] = {}
        used = 0
        for c in constraints:
            if c.stage_param_key is not None and c.n_stage_params:
                self._c_slices[id(c)] = slice(used, used + c.n_stage_params)
                used += c.n_stage_params
            g, lo, hi = c.expr(q, u, self._pred(c, xy, Z, c_sym))
            if isinstance(c, BoxConstraint) and not cs.depends_on(g, cs.vertcat(q, xy, Z)):
                idx = np.asarray(c.index, dtype=np.intp)
                self.lb_u[idx] = np.maximum(self.lb_u[idx], lo)
                self.ub_u[idx] = np.minimum(self.ub_u[idx], hi)
                self.box_cons.append(c)
                continue
            if robot.is_free and cs.depends_on(g, q):
                raise ParameterError(controller, "constraints", f"constraint '{c.name}' reads q_k, which the free "
                                                                f"camera's MPC does not predict")
            j = len(self.stage_cons)
            self.stage_cons.append(c)
            names += c.expr_names
            lo_all.append(np.asarray(lo, dtype=float))
            hi_all.append(np.asarray(hi, dtype=float))
            soft_of += [j if c.soft else -1] * int(g.numel())
            unit += [c.slack_unit] * int(g.numel())
        self.m = len(names)
        self.row_names = names
        self.g_lo = np.clip(np.concatenate(lo_all) if lo_all else np.zeros(0), -BIG, BIG)
        self.g_hi = np.clip(np.concatenate(hi_all) if hi_all else np.zeros(0), -BIG, BIG)
        self.slack_unit = np.asarray(unit, dtype=float)
        self.soft_cons = [c for c in self.stage_cons if c.soft]
        soft_index = {j: i for i, j in enumerate(j for j, c in enumerate(self.stage_cons) if c.soft)}
        #: per stage row, the slack column of its soft constraint (-1: a hard row)
        self.slack_col = np.array([soft_index.get(j, -1) for j in soft_of], dtype=int)
        self._tiled: tuple[Any, ...] | None = None  # active(): the bounds' bands and names over N stages

    def _pred(self, c: Constraint, xy: cs.SX, Z: cs.SX, c_sym: cs.SX) -> dict[str, Any]:
        """What constraint c's ``expr`` gets as ``pred``: the features, the depths, and its stage parameters."""
        pred: dict[str, Any] = {"xy": xy, "depth": Z}
        sl = self._c_slices.get(id(c))
        if sl is not None and c.stage_param_key is not None:
            pred[c.stage_param_key] = c_sym[sl]
        return pred

    def stage(self, q: cs.SX, u: cs.SX, xy: cs.SX, Z: cs.SX, c: cs.SX) -> cs.SX:
        """Stacked stage rows g_k (m, 1) of every stage constraint; c (nc, 1): the stage parameters."""
        gs = [con.expr(q, u, self._pred(con, xy, Z, c))[0] for con in self.stage_cons]
        return cs.vertcat(*gs) if gs else cs.SX(0, 1)

    def stage_values(self, N: int, down: np.ndarray | None = None, up: np.ndarray | None = None) -> np.ndarray:
        """The stage parameters (N, nc) of one step: the joint-position limit's recovery bounds, from ``down`` and
        ``up`` (N, nv), the most recovering command sequences the rate rows allow (None: the plain recovery
        rate; :meth:`~vservo.constraints.joints.JointPositionLimit.recovery_bounds`)."""
        out = np.zeros((N, self.nc))
        for c in self.stage_cons:
            sl = self._c_slices.get(id(c))
            if sl is None:
                continue
            if not isinstance(c, JointPositionLimit):
                raise TypeError(f"StageRows: no stage parameters known for constraint '{c.name}'")
            out[:, sl] = c.recovery_bounds(down, up)  # (N, k) or (1, k), broadcast over the stages
        return np.minimum(np.maximum(out, -BIG), BIG)

    def active(self, N: int, g_lin: np.ndarray, Uf: np.ndarray, tol: float,
               duals: tuple[np.ndarray, np.ndarray] | None = None) -> list[str]:
        """Names of the rows and boxes met within ``tol (1 + |bound|)`` by stage rows g_lin (mN,) and inputs Uf
        (N nv,) and, given the signs of the solver's multipliers ``duals`` = (boxes (N nv,), rows (mN,)), with
        a multiplier of that side."""
        active: set[str] = set()
        box_sign = duals[0].reshape(N, self.nv) if duals is not None else None
        if g_lin.size:
            if self._tiled is None or self._tiled[0] != (N, tol):
                glo, ghi = np.tile(self.g_lo, N), np.tile(self.g_hi, N)
                self._tiled = ((N, tol), ghi - tol * (1 + np.abs(ghi)), glo + tol * (1 + np.abs(glo)),
                               np.tile(np.array(self.row_names, dtype=object), N))
            _, hi_band, lo_band, names = self._tiled
            up, dn = g_lin >= hi_band, g_lin <= lo_band
            if duals is not None:
                up &= duals[1] > 0
                dn &= duals[1] < 0
            active.update(f"{nm}.upper" for nm in names[up])
            active.update(f"{nm}.lower" for nm in names[dn])
        Uk_all = Uf.reshape(N, self.nv)
        for c in self.box_cons:
            idx = np.asarray(c.index, dtype=np.intp)
            ub, lb = self.ub_u[idx], self.lb_u[idx]
            at_up = Uk_all[:, idx] >= ub - tol * (1 + np.abs(ub))
            at_lo = Uk_all[:, idx] <= lb + tol * (1 + np.abs(lb))
            if box_sign is not None:
                at_up &= box_sign[:, idx] > 0
                at_lo &= box_sign[:, idx] < 0
            for j in np.flatnonzero(at_up.any(axis=0)):
                active.add(f"{c.name}[{c.labels[j]}.upper]")
            for j in np.flatnonzero(at_lo.any(axis=0)):
                active.add(f"{c.name}[{c.labels[j]}.lower]")
        return sorted(active)
