"""Exception hierarchy: one root, subclasses that carry the data a caller needs."""

from __future__ import annotations


class VservoError(Exception):
    """Root of every error vservo raises on purpose."""


class ProblemError(VservoError, ValueError):
    """A problem file (or a problem override) is invalid.

    Attributes name the file, the key (dotted, e.g. ``robot.q0``) and what was expected.
    """

    def __init__(self, file: str | None, key: str | None, message: str) -> None:
        self.file = file
        self.key = key
        self.detail = message
        where = file or "<problem>"
        if key:
            where += f": key '{key}'"
        super().__init__(f"{where}: {message}")


class ParameterError(VservoError, ValueError):
    """A controller name or controller parameter is invalid."""

    def __init__(self, controller: str, key: str | None, message: str) -> None:
        self.controller = controller
        self.key = key
        where = f"controller '{controller}'"
        if key:
            where += f", parameter '{key}'"
        super().__init__(f"{where}: {message}")


class SolverError(VservoError, RuntimeError):
    """A numerical solver failed; the controller turns it into a safe stop."""

    def __init__(self, solver: str, message: str) -> None:
        self.solver = solver
        super().__init__(f"solver '{solver}': {message}")


class InsufficientFeatures(VservoError):
    """Fewer usable features than a controller needs in this frame (the robot is stopped for the step).

    ``found`` is how many usable features the frame has, ``needed`` the minimum.
    """

    def __init__(self, found: int, needed: int, message: str = "") -> None:
        self.found = found
        self.needed = needed
        super().__init__(message or f"{found} usable feature(s) in this frame; at least {needed} needed")
