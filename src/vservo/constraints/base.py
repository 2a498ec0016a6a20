"""The two kinds of constraint: general linear rows, and boxes on the velocity command (docs/architecture.md).

Every constraint is built from a :class:`~vservo.problem.Problem` and gives two views of one bound:

**QP view (one control step).** ``rows(state, dt) -> (G, h)``: linear rows ``G @ u <= h`` in the
decision variable ``u`` (joint velocities q̇ for an arm, the camera twist (v, w) for the free
camera), built from the step's :class:`~vservo.state.ServoState`, in the bounded quantity's own
units (rad, rad/s, px, m …), so a slack on a row is read in those units. ``row_names`` names the
rows (fixed in number and order for a problem, so a solver's sparsity never changes);
``rows(state, dt, out=(G, h))`` writes into given arrays. A :class:`BoxConstraint` bounds ``u``
component-wise: ``bounds(state, dt) -> (lo, hi)`` over ``u[index]``, ``box(state, dt)`` over the
whole of ``u`` (±inf off ``index``), and its ``rows`` are the same bounds as ``[I; -I]`` rows.

**MPC view (one prediction stage).** ``expr(q_k, u_k, pred) -> (g, lower, upper)`` meaning
``lower <= g <= upper``, with ``u_k`` (nv, 1) the velocity held over the stage and ``q_k`` (nq, 1)
the configuration that stage reaches (``q_k = q_{k-1} + dt·u_k``), CasADi columns; ``pred`` maps
the stage's predicted quantities: ``"xy"`` (2n, 1) normalised features stacked (x0, y0, x1, …) as
in ``ServoState.e``; ``"depth"`` (n, 1) point depths; ``"u_prev"`` (nv, 1) the velocity of the
stage before (for the first stage: the command last sent); ``"dt"`` the stage length (s, default
``sim.dt``); ``pred[stage_param_key]`` (``n_stage_params``, 1) parameters the constraint takes per
stage, when a controller gives them. A constraint reads only the keys it needs (``reads``).
``expr_names`` names g's entries.

Stateful constraints (the acceleration limit) learn the command sent the period before through
``set_previous(u)``; a controller calls it on every constraint before building a step's rows.

``soft``: a controller may relax the bound with a slack when the hard problem is infeasible
(visibility and retreat); ``slack_unit`` (row units per unit of slack) lets one slack weight serve
every soft constraint.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

if TYPE_CHECKING:
    from ..problem import Problem
    from ..state import ServoState


def image_jacobian(state: ServoState) -> np.ndarray:
    """``L @ J`` (2n, nv): the feature velocities per unit ``u`` (``ServoState.LJ``, computed once per state)."""
    return state.LJ


def frozen(a: Any) -> np.ndarray:
    """A read-only float copy (bounds handed out every step without a copy)."""
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


class Constraint(ABC):
    """A bound on the servo loop: linear rows for the QP, CasADi expressions for the MPC (module docstring)."""

    #: short name, the key of the registry and the prefix of every row name
    name: ClassVar[str]
    #: may be relaxed with a slack when the hard problem is infeasible
    soft: ClassVar[bool] = False
    #: a soft constraint's slack is counted in this unit of its rows (1 px; 1 mm for the retreat)
    slack_unit: ClassVar[float] = 1.0
    #: keys of ``pred`` that ``expr`` reads
    reads: ClassVar[frozenset[str]] = frozenset()
    #: part of the default set of ``constraints_for`` (False: asked for by name, e.g. needs ``u_prev``)
    default: ClassVar[bool] = True

    #: the key of ``pred`` under which an MPC may give this constraint parameters of its own per stage
    #: (``n_stage_params`` of them; the joint-position limit's recovery bounds); None: it takes none
    stage_param_key: ClassVar[str | None] = None

    nv: int

    @property
    def n_stage_params(self) -> int:
        """Length of ``pred[stage_param_key]`` (0: none)."""
        return 0

    @classmethod
    @abstractmethod
    def from_problem(cls, problem: Problem, **options: Any) -> Constraint:
        """Build from a problem's ``[limits]``, its robot's limits and the controller's robot and camera."""

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        """Whether the problem has this bound at all (e.g. joint limits only for arms)."""
        return True

    @property
    def is_box(self) -> bool:
        """Whether this bounds ``u`` component-wise (the same as ``isinstance(c, BoxConstraint)``)."""
        return isinstance(self, BoxConstraint)

    @property
    @abstractmethod
    def row_names(self) -> list[str]:
        """Names of the rows of ``rows()``, in order."""

    @property
    def n_rows(self) -> int:
        return len(self.row_names)

    @abstractmethod
    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """(G (m, nv), h (m,)): ``G @ u <= h`` keeps the bounded quantity inside over the next step.

        ``out``: optional (G, h) arrays of those shapes written in place and returned.
        """

    @property
    @abstractmethod
    def expr_names(self) -> list[str]:
        """Names of the entries of ``expr()``'s ``g``, in order."""

    @abstractmethod
    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        """(g, lower, upper) over one MPC stage's predicted quantities (module docstring)."""

    def set_previous(self, u_prev: np.ndarray) -> None:  # noqa: B027 (optional hook)
        """The command sent the period before (only stateful constraints keep it)."""


class RowConstraint(Constraint):
    """General linear rows ``G u <= h`` (visibility, retreat): the QP gets them as its ``G, h``."""


class BoxConstraint(Constraint):
    """Bounds on a subset ``index`` of u; rows = [upper rows; lower rows], named ``name[label.upper|lower]``.

    Subclasses implement ``bounds`` (over ``index``); ``_row_scale`` converts the rows to the bounded
    quantity's unit (dt for the joint positions: rad rather than rad/s).
    """

    index: np.ndarray
    labels: list[str]

    @abstractmethod
    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) over ``u[index]`` (may be read-only; do not modify)."""

    def _row_scale(self, dt: float) -> float:
        return 1.0

    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.bounds(state, dt)
        k = self.index.size
        G, h = out if out is not None else (np.empty((2 * k, self.nv)), np.empty(2 * k))
        c = self._row_scale(dt)
        G[:] = 0.0
        r = np.arange(k)
        G[r, self.index] = c
        G[k + r, self.index] = -c
        h[:k] = c * hi
        h[k:] = -c * lo
        return G, h

    def box(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(lb, ub) (nv,): ``bounds`` on ``index``, ±inf elsewhere."""
        lo, hi = self.bounds(state, dt)
        lb = np.full(self.nv, -np.inf)
        ub = np.full(self.nv, np.inf)
        lb[self.index] = lo
        ub[self.index] = hi
        return lb, ub

    @property
    def row_names(self) -> list[str]:
        return [f"{self.name}[{s}.upper]" for s in self.labels] + [f"{self.name}[{s}.lower]" for s in self.labels]

    @property
    def expr_names(self) -> list[str]:
        return [f"{self.name}[{s}]" for s in self.labels]
