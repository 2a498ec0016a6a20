"""The hard boxes on one command and the final projection onto them, shared by ``qp`` and ``mpc``.

A command leaves a constrained controller only after :func:`project_command` has put it inside the
robot's hard limits, as the plant will check them (``vservo.plant``):

- velocity ``|u| <= v``;
- acceleration from the last command ``|u − u₁| <= a·dt``;
- jerk at the robot's rate: the plant ramps each command over the control period, so the
  acceleration changes between two periods within one robot period h: ``|u − 2u₁ + u₂| <= j·dt·h``
  (``h = dt`` when the robot runs at the control rate);
- the hand's Cartesian speeds ``|J_v u| <= c_v`` and ``|J_w u| <= c_w`` (camera frame).

Each box is shrunk by a relative ``SHRINK`` and an absolute ``EPSILON`` (in the box's units), so a
command on a bound stays inside it after the plant's own arithmetic on any machine. The boxes of
the rates always contain a command reachable from the last ones; where the velocity box does not
meet them (after a command the robot could not follow) the rates win: the robot cannot do otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..problem import Problem

#: relative margin each hard box is shrunk by (far above float rounding, far below any tolerance)
SHRINK = 1e-6
#: absolute margin (rad/s, m/s per component of the box)
EPSILON = 1e-9


@dataclass
class Projection:
    """What the projection did to one command: whether it changed it and by how much."""

    changed: bool
    max_change: float  # largest |Δu_i| (rad/s or m/s)
    relative_change: float  # largest |Δu_i| / the component's velocity limit (or / |u|_inf where unbounded)
    cartesian_scale: float  # the factor the Cartesian limits scaled the command's change by (1: none)

    def as_dict(self) -> dict[str, float | bool]:
        return {"changed": self.changed, "max_change": self.max_change, "relative_change": self.relative_change,
                "cartesian_scale": self.cartesian_scale}


class CommandBoxes:
    """The robot's hard limits on one command (module docstring), shrunk by the projection's margin."""

    def __init__(self, velocity: np.ndarray, acceleration: np.ndarray, jerk: np.ndarray, dt: float,
                 robot_dt: float | None = None, cartesian: np.ndarray | None = None) -> None:
        if not dt > 0:
            raise ValueError(f"CommandBoxes: dt must be > 0, got {dt!r}")
        h = dt if robot_dt is None else float(robot_dt)
        if not 0 < h <= dt * (1 + 1e-9):
            raise ValueError(f"CommandBoxes: robot_dt must be in (0, dt], got {robot_dt!r}")
        keep = 1.0 - SHRINK
        self.dt, self.robot_dt = float(dt), h
        self.v = np.asarray(velocity, dtype=float) * keep - EPSILON
        self.a_step = np.asarray(acceleration, dtype=float) * dt * keep - EPSILON
        self.j_step = np.asarray(jerk, dtype=float) * dt * h * keep - EPSILON
        c = np.full(2, np.inf) if cartesian is None else np.asarray(cartesian, dtype=float)
        self.cartesian = c * keep
        self.has_rates = bool(np.isfinite(self.a_step).any() or np.isfinite(self.j_step).any())
        self.has_cartesian = bool(np.isfinite(self.cartesian).any())
        self._has_jerk = bool((np.isfinite(self.j_step) & np.isfinite(self.v)).any())
        self._js = np.where(np.isfinite(self.j_step) & np.isfinite(self.v), self.j_step, np.inf)
        vel = np.asarray(velocity, dtype=float)
        self._scale = np.where(np.isfinite(vel), vel, np.nan)

    @classmethod
    def from_problem(cls, problem: Problem) -> CommandBoxes:
        """The boxes of ``problem.actuator_limits`` at the control period ``sim.dt`` and the robot's rate."""
        lim = problem.actuator_limits
        dt = problem.sim.dt
        m = lim.robot_periods(dt)
        return cls(lim.velocity, lim.acceleration, lim.jerk, dt, dt / m, lim.cartesian)

    def _jerk_velocity_box(self, u1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The velocity box as the jerk lets it be approached: after a change d, the following changes shrink by
        at most js = j·dt·h each, so the speed grows by up to d²/(2 js) more; u + d²/(2 js) <= v with d = u − u₁
        gives d <= −js + sqrt(js² + 2 js (v − u₁)) (and the mirror below)."""
        js = self._js
        with np.errstate(invalid="ignore"):
            up = u1 + np.sqrt(js * js + 2.0 * js * np.maximum(self.v - u1, 0.0)) - js
            dn = u1 - np.sqrt(js * js + 2.0 * js * np.maximum(self.v + u1, 0.0)) + js
        hi = np.where(np.isfinite(js), np.minimum(up, self.v), self.v)
        lo = np.where(np.isfinite(js), np.maximum(dn, -self.v), -self.v)
        return lo, hi

    def rate_box(self, u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): the acceleration and jerk boxes from the last two commands u₁, u₂, never empty (the
        acceleration box wins where the jerk box leaves it: a command already outside the rates)."""
        lo, hi = u1 - self.a_step, u1 + self.a_step
        centre = 2.0 * u1 - u2
        jlo, jhi = centre - self.j_step, centre + self.j_step
        lo2, hi2 = np.maximum(lo, jlo), np.minimum(hi, jhi)
        empty = lo2 > hi2
        if empty.any():  # keep the acceleration box's point nearest the jerk box
            near = np.where(jlo > hi, hi, lo)
            lo2 = np.where(empty, near, lo2)
            hi2 = np.where(empty, near, hi2)
        return lo2, hi2

    def box(self, u1: np.ndarray, u2: np.ndarray, lb: np.ndarray | None = None, ub: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): the velocity box, any further box (lb, ub: the controller's own, e.g. the joint positions)
        and the rate boxes intersected; where they do not meet, the rate box's point nearest the others."""
        lo, hi = -self.v, self.v.copy()
        if self._has_jerk:  # the velocity box reached no faster than the jerk lets the acceleration die out
            lo, hi = self._jerk_velocity_box(u1)
        if lb is not None:
            lo = np.maximum(lo, lb)
        if ub is not None:
            hi = np.minimum(hi, ub)
        if not self.has_rates:
            return lo, np.maximum(hi, lo)
        rlo, rhi = self.rate_box(u1, u2)
        lo2, hi2 = np.maximum(lo, rlo), np.minimum(hi, rhi)
        empty = lo2 > hi2
        if empty.any():
            near = np.where(hi < rlo, rlo, rhi)
            lo2 = np.where(empty, near, lo2)
            hi2 = np.where(empty, near, hi2)
        return lo2, hi2

    def project(self, u: np.ndarray, u1: np.ndarray, u2: np.ndarray, J: np.ndarray | None = None,
                lb: np.ndarray | None = None, ub: np.ndarray | None = None) -> tuple[np.ndarray, Projection]:
        """``u`` clipped into :meth:`box`, then, if the hand's speeds (``J`` (6, nv) @ u, camera frame) exceed the
        Cartesian limits (under jerk limits: as the jerk lets them be approached, :func:`cartesian_ceiling`),
        moved back along the segment towards the box's point nearest zero (which the box holds) until they do
        not. Returns the command and what changed."""
        u = np.asarray(u, dtype=float)
        lo, hi = self.box(u1, u2, lb, ub)
        out = np.minimum(np.maximum(u, lo), hi)
        cscale = 1.0
        if self.has_cartesian and J is not None:
            anchor = np.minimum(np.maximum(np.zeros_like(u), lo), hi)
            limit = cartesian_ceiling(J, u1, self.cartesian, self._js) if self._has_jerk else self.cartesian
            s = _segment_scale(J, anchor, out - anchor, limit)
            if s < 1.0:
                out = anchor + s * (out - anchor)
                cscale = s
        diff = np.abs(out - u)
        max_change = float(diff.max()) if diff.size else 0.0
        changed = max_change > 0.0
        rel = 0.0
        if changed:
            with np.errstate(invalid="ignore", divide="ignore"):
                r = diff / self._scale
            finite = np.isfinite(r)
            ref = float(np.max(np.abs(u))) or 1.0
            rel = float(max(np.max(r[finite]) if finite.any() else 0.0,
                            np.max(diff[~finite]) / ref if (~finite).any() else 0.0))
        return out, Projection(changed, max_change, rel, cscale)


def cartesian_ceiling(J: np.ndarray, u1: np.ndarray, cartesian: np.ndarray, jerk_step: np.ndarray) -> np.ndarray:
    """The hand's speed limits (2,) for the next command as the jerk lets them be approached from the last
    command ``u1``: a speed s rising by d per period can shrink its rise by only about js per period (js: the
    joints' jerk steps ``jerk_step`` seen through J, shared among them), so it rises by up to d²/(2 js) more and
    is capped at s₁ − js + sqrt(js² + 2 js (c − s₁)); unbounded jerk steps leave ``cartesian`` as it is. Without
    it a command that stopped accelerating the hand at its limit overshot it (2.71 rad/s against 2.5 on the
    panda: the jerk box kept the acceleration up for several periods)."""
    out = np.asarray(cartesian, dtype=float).copy()
    js_all = np.asarray(jerk_step, dtype=float)
    if not np.isfinite(js_all).all():
        return out
    tw1 = J @ u1
    for i, part in enumerate((slice(0, 3), slice(3, 6))):
        c = float(out[i])
        if not np.isfinite(c):
            continue
        js = float(np.linalg.norm(J[part] @ js_all)) / max(1, js_all.size)
        s1 = float(np.linalg.norm(tw1[part]))
        out[i] = min(c, s1 - js + float(np.sqrt(js * js + 2.0 * js * max(c - s1, 0.0))))
    return out


def _segment_scale(J: np.ndarray, base: np.ndarray, step: np.ndarray, limit: np.ndarray) -> float:
    """The largest s in [0, 1] with |J_v (base + s step)| <= limit[0] and |J_w (base + s step)| <= limit[1]
    (0 when the base itself is beyond a limit)."""
    tw0, tw1 = J @ base, J @ step
    s = 1.0
    for part, lim in ((slice(0, 3), limit[0]), (slice(3, 6), limit[1])):
        if not np.isfinite(lim):
            continue
        b, d = tw0[part], tw1[part]
        # |b + s d|^2 = lim^2: the larger root of (d.d) s^2 + 2 (b.d) s + (b.b - lim^2)
        A, B, C = float(d @ d), float(b @ d), float(b @ b) - lim * lim
        if C > 0:
            return 0.0
        if A <= 0 or A + 2 * B + C <= 0:
            continue
        root = (-B + np.sqrt(max(B * B - A * C, 0.0))) / A
        s = min(s, max(0.0, root))
    return s


def cartesian_speeds(J: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """The hand's translation and rotation speeds |J_v u|, |J_w u| (camera frame)."""
    tw = J @ np.asarray(u, dtype=float)
    return float(np.linalg.norm(tw[:3])), float(np.linalg.norm(tw[3:]))
