"""Exception hierarchy: one root, subclasses that carry the data a caller needs."""

from __future__ import annotations

import importlib
from types import ModuleType


class VservoError(Exception):
    """Root of every error vservo raises on purpose."""


class InputError(VservoError, ValueError):
    """Bad input from the user (a file, a key, an argument): the command line exits 2."""


class ProblemError(InputError):
    """A problem file (or a problem override) is invalid.

    Attributes name the file, the key (dotted, e.g. ``robot.q0``) and what was expected. A key that
    starts with ``-`` is a command-line argument (``--suite``) and is named as such.
    """

    def __init__(self, file: str | None, key: str | None, message: str) -> None:
        self.file = file
        self.key = key
        self.detail = message
        if key and key.startswith("-") and file is None:
            where = key
        else:
            where = file or "<problem>"
            if key:
                where += f": key '{key}'"
        super().__init__(f"{where}: {message}")


class ParameterError(InputError):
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


class UsageError(InputError):
    """A command-line argument is invalid (the CLI exits 2): names the argument and what was expected."""

    def __init__(self, argument: str, message: str) -> None:
        self.argument = argument
        self.detail = message
        super().__init__(f"{argument}: {message}")


class SetupError(VservoError):
    """This machine lacks something a command needs (a system library, a rendering backend): exit 1,
    with what is missing and how to provide it."""


class InsufficientFeatures(VservoError):
    """Fewer usable features than a controller needs in this frame (the robot is stopped for the step).

    ``found`` is how many usable features the frame has, ``needed`` the minimum.
    """

    def __init__(self, found: int, needed: int, message: str = "") -> None:
        self.found = found
        self.needed = needed
        super().__init__(message or f"{found} usable feature(s) in this frame; at least {needed} needed")


class MissingExtra(InputError):
    """A feature needs an optional dependency that is not installed (the CLI exits 2 with the install line)."""

    def __init__(self, feature: str, extra: str, module: str) -> None:
        self.feature = feature
        self.extra = extra
        self.module = module
        super().__init__(f"{feature} needs the '{module}' package, which is not installed: "
                         f"pip install 'vservo[{extra}]'")


def require_extra(module: str, extra: str, feature: str) -> ModuleType:
    """Import ``module`` for ``feature``; MissingExtra naming ``vservo[extra]`` where it is not installed.

    Only a missing module counts: a module that is installed but fails to load raises its own error.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module.split(".")[0] == exc.name.split(".")[0]:
            raise MissingExtra(feature, extra, exc.name) from None
        raise
