"""Bounds on the change of the input over the horizon: acceleration (Δu) and jerk (Δ²u) rows.

With ``u_{-1}``, ``u_{-2}`` the commands sent at the two previous control steps, the rows over
``U = (u_0 … u_{N-1})`` are, per component j with a finite limit::

    |u_0 − u_{-1}| <= a_j dt            |u_k − u_{k-1}| <= a_j Tp            (k = 1 … N−1)
    |u_0 − 2u_{-1} + u_{-2}| <= j_j dt h  |u_k − 2u_{k-1} + u_{k-2}| <= j_j Tp h  (k = 1 … N−1)

(the first stage changes over one control period, the later ones over one prediction period; h is the
robot's period, over which the plant's ramp of the commands changes its acceleration, h = dt when the
robot runs at the control rate). They
are linear and constant in U, so they enter the QP as fixed rows ``D U`` whose bounds move with the
commands sent.

A jerk row of stage k >= 1 is implied by the acceleration rows of stages k and k−1 when
``a_j (step_k + step_(k−1)) <= j_j step_k h`` (``|Δ²u_k| <= |Δu_k| + |Δu_(k−1)|``): on the panda's
data sheet (a <= 20 rad/s², j >= 3750 rad/s³ at a 10 ms stage) every one of them is. :attr:`InputRates.needed`
marks the rows a QP without slack must carry; the dense QP's cost grows with its rows.

:meth:`InputRates.extremes` gives, from the same commands, the sequences that move each component
towards ``±level`` as fast as these rows allow: feasible for them by construction, they bound what
a constraint may ask of the horizon (the joint-position limit's return from beyond its margin).
"""

from __future__ import annotations

import casadi as cs
import numpy as np

from ...mpc_codegen import BufferedCall, load_or_compile, structure_key


class InputRates:
    """The acceleration and jerk rows of one MPC (module docstring); ``rows == 0`` when nothing is bounded."""

    def __init__(self, horizon: int, nv: int, dt: float, Tp: float, acceleration: np.ndarray, jerk: np.ndarray,
                 labels: list[str], robot_dt: float | None = None) -> None:
        N = horizon
        # the plant ramps each command over the period at the robot's rate: the acceleration changes between
        # two stages within one robot period h, so a jerk row bounds Δ²u by j·step·h (h = step: held commands)
        h = dt if robot_dt is None else float(robot_dt)
        self.h = h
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
                    lim.append(lims[j] * (step if order == 1 else step * min(h, step)))
                    names.append(f"{kind}[{labels[j]}]@{k + 1}")
                    self._c1.append(c1)
                    self._c2.append(c2)
                    self._comp.append(j)
        self.D = np.array(D) if D else np.zeros((0, N * nv))
        #: per row, whether the other rows do not imply it (module docstring); the hard QP needs only these
        self.needed = np.ones(len(names), dtype=bool)
        for i, name in enumerate(names):
            k = int(name.rsplit("@", 1)[1]) - 1
            j = self._comp[i]
            if name.startswith("jerk") and k >= 1 and np.isfinite(acc[j]) and acc[j] > 0:
                step, prev = (Tp, dt if k == 1 else Tp)
                self.needed[i] = not acc[j] * (step + prev) <= jerk[j] * step * min(h, step)
        self.limit = np.array(lim)
        self.names = names
        self.rows = len(names)
        self._c1a, self._c2a = np.array(self._c1), np.array(self._c2)
        self._idx = np.array(self._comp, dtype=int)
        self.N, self.nv, self.dt, self.Tp = N, nv, float(dt), float(Tp)
        #: an acceleration row bounds some component (the robot cannot stop at once)
        self.brakes = bool(np.any(np.isfinite(acc) & (acc > 0)))
        self._acc = np.where(np.isfinite(acc) & (acc > 0), acc, np.inf)
        self._jerk = np.where(np.isfinite(jerk) & (jerk > 0), jerk, np.inf)
        self._compiled: BufferedCall | None = None
        self._limits2: list[np.ndarray] = []

    def build(self, compile: bool = True) -> str:
        """Compile (or load) :meth:`extremes`' recursion as one function of the commands sent (the same
        operations in the same order: the same numbers as the numpy loop); returns the codegen status."""
        N, n2 = self.N, 2 * self.nv
        u1, u2, target, a0, aT, j0, jT = (cs.SX.sym(nm, n2) for nm in ("u1", "u2", "target", "a0", "aT", "j0", "jT"))
        u, d, outs = u1, u1 - u2, []
        for k in range(N):
            a, j = (a0, j0) if k == 0 else (aT, jT)
            change = cs.fmin(cs.fmax(cs.fmin(cs.fmax(target - u, cs.fmax(-a, d - j)), cs.fmin(a, d + j)), -a), a)
            u = u + change
            d = change
            outs.append(u)
        f = cs.Function("mpc_rate_extremes", [u1, u2, target, a0, aT, j0, jT], [cs.horzcat(*outs)])
        cf = load_or_compile("mpc_rate_extremes", structure_key({"N": N, "n2": n2, "f": f.serialize()}), lambda: f,
                             compile=compile)
        self._compiled = BufferedCall(cf.function)
        self._limits2 = [np.tile(v, 2) for v in (self._acc * self.dt, self._acc * self.Tp,
                                                 self._jerk * self.dt * self._h(self.dt),
                                                 self._jerk * self.Tp * self._h(self.Tp))]
        return cf.status

    def _h(self, step: float) -> float:
        """The time over which the acceleration changes between two stages of length ``step``."""
        return min(self.h, step)

    def bounds(self, u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of ``D U`` given the previous commands u_{-1} = u1 and u_{-2} = u2."""
        known = self._c1a * u1[self._idx] + self._c2a * u2[self._idx] if self.rows else np.zeros(0)
        return -self.limit - known, self.limit - known

    def extremes(self, u1: np.ndarray, u2: np.ndarray, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(down, up), each (N, nv): from the commands sent u_{-1} = u1 and u_{-2} = u2, the inputs u_0 … u_{N-1}
        that move each component towards ``-level`` (down) or ``+level`` (up) as fast as the acceleration
        and jerk rows allow, and then hold it (or, where the jerk forbids stopping at once, go on
        as little as it allows). Every row of :attr:`D` holds for each of them (when u1, u2 kept the rows)."""
        lv = np.minimum(np.broadcast_to(np.asarray(level, dtype=float), (self.nv,)), BIG_LEVEL)
        u1, u2 = np.asarray(u1, dtype=float), np.asarray(u2, dtype=float)
        # Both directions in one pass: "up" is "down" of the mirrored commands, negated back.
        if self._compiled is not None:
            out = self._compiled(np.concatenate([u1, -u1]), np.concatenate([u2, -u2]), np.concatenate([-lv, -lv]),
                                 *self._limits2)[0]
            return out[:, :self.nv], -out[:, self.nv:]
        out = self._towards(np.stack([u1, -u1]), np.stack([u2, -u2]), np.stack([-lv, -lv]))
        return out[:, 0], -out[:, 1]

    def _towards(self, u1: np.ndarray, u2: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Inputs (N, …, nv) from u1 towards ``target`` (per component; leading axes batched), each change within
        the rows' bounds."""
        u, d = u1.copy(), u1 - u2
        out = np.empty((self.N, *u.shape))
        steps = {self.dt: (self._acc * self.dt, self._jerk * self.dt * self._h(self.dt)),
                 self.Tp: (self._acc * self.Tp, self._jerk * self.Tp * self._h(self.Tp))}
        mx, mn = np.maximum, np.minimum  # clip(x, lo, hi) = min(max(x, lo), hi), without np.clip's overhead
        with np.errstate(invalid="ignore"):
            for k in range(self.N):
                amax, jmax = steps[self.dt if k == 0 else self.Tp]
                # as far as the acceleration allows towards the target, within the jerk's reach of the last
                # change, then within the acceleration again (the jerk's window may lie outside it)
                gap = target - u
                if not (gap.any() or d.any()):  # at the target and at rest: held from here on
                    out[k:] = u
                    break
                change = mn(mx(mn(mx(gap, mx(-amax, d - jmax)), mn(amax, d + jmax)), -amax), amax)
                u = u + change
                d = change
                out[k] = u
        return out


#: stands for an unbounded level in :meth:`InputRates.extremes` (finite, so that the arithmetic stays finite)
BIG_LEVEL = 1e20
