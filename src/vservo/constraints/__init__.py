"""Constraint objects shared by the QP and MPC controllers (docs/architecture.md): one registry, two kinds.

:class:`BoxConstraint` (bounds on the velocity command: joint position, velocity, acceleration, the
free camera's twist; hard) and :class:`RowConstraint` (general linear rows: visibility and camera
retreat, view angle; soft). Each gives QP rows and CasADi expressions of the same meaning (``base`` module
docstring for the two views). :func:`constraints_for` gives the applicable set for a problem.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

from .base import BoxConstraint, Constraint, RowConstraint, image_jacobian
from .image import RetreatLimit, VisibilityLimit
from .joints import CameraTwistLimit, JointAccelerationLimit, JointPositionLimit, JointVelocityLimit
from .view import ViewAngleLimit

if TYPE_CHECKING:
    from ..problem import Problem

__all__ = [
    "CONSTRAINT_TYPES",
    "DEFAULT_CONSTRAINTS",
    "BoxConstraint",
    "CameraTwistLimit",
    "Constraint",
    "JointAccelerationLimit",
    "JointPositionLimit",
    "JointVelocityLimit",
    "RetreatLimit",
    "RowConstraint",
    "ViewAngleLimit",
    "VisibilityLimit",
    "constraints_for",
    "image_jacobian",
]

#: every constraint by name, in the order ``constraints_for`` returns them (hard before soft)
CONSTRAINT_TYPES: dict[str, type[Constraint]] = {
    c.name: c for c in (JointPositionLimit, JointVelocityLimit, JointAccelerationLimit, CameraTwistLimit,
                        VisibilityLimit, RetreatLimit, ViewAngleLimit)
}
#: what ``constraints_for(problem)`` builds without names (the acceleration limit is asked for by name)
DEFAULT_CONSTRAINTS: tuple[str, ...] = tuple(n for n, c in CONSTRAINT_TYPES.items() if c.default)


def constraints_for(problem: Problem, names: Iterable[str] | None = None,
                    options: Mapping[str, Mapping[str, Any]] | None = None) -> list[Constraint]:
    """The constraints that apply to ``problem``: those of ``names`` (default :data:`DEFAULT_CONSTRAINTS`).

    ``names``: keys of :data:`CONSTRAINT_TYPES`; ``options``: per-name keyword arguments of
    ``from_problem``. Returned hard constraints first, then soft ones.
    """
    options = dict(options or {})
    wanted = list(DEFAULT_CONSTRAINTS if names is None else names)
    unknown = [n for n in wanted if n not in CONSTRAINT_TYPES]
    if unknown:
        raise ValueError(f"constraints_for: unknown constraint name(s) {', '.join(map(repr, unknown))} "
                         f"(expected some of: {', '.join(CONSTRAINT_TYPES)})")
    bad = [k for k in options if k not in CONSTRAINT_TYPES]
    if bad:
        raise ValueError(f"constraints_for: options for unknown constraint(s) {', '.join(map(repr, bad))}")
    out = [CONSTRAINT_TYPES[n].from_problem(problem, **options.get(n, {}))
           for n in wanted if CONSTRAINT_TYPES[n].applies_to(problem)]
    return sorted(out, key=lambda c: c.soft)
