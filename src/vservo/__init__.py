"""vservo: constrained, optimisation-centred visual servoing.

Load a problem, build a controller, simulate, read the metrics::

    import vservo
    problem = vservo.load_problem("problems/seed/rotz-90.toml")
    traj = vservo.simulate(problem, vservo.make_controller("ibvs", gain=1.0))
    print(traj.metrics.status, traj.metrics.max_retreat_m)

A controller of your own subclasses :class:`Controller` (``name``, ``PARAMS`` of :class:`Param`,
``compute(state: ServoState) -> u``, setting ``last_info`` to a :class:`StepInfo`), registers with
``vservo.controllers.register`` and may build its bounds with :func:`constraints_for`; a camera of
your own is a :class:`Sensor` giving a :class:`Measurement` per frame (``simulate(..., sensor=...)``).
"""

from __future__ import annotations

import sys
import types
from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .camera import PinholeCamera
    from .constraints import constraints_for
    from .controllers import Controller, Param, StepInfo, available_controllers, make_controller
    from .errors import InsufficientFeatures, ParameterError, ProblemError, SolverError, VservoError
    from .metrics import Metrics
    from .problem import Problem, load_problem, problem_from_dict
    from .sensing import Measurement, Sensor
    from .simulate import simulate
    from .state import ServoContext, ServoState
    from .trajectory import Trajectory

# The public names resolve on first use (PEP 562): ``import vservo`` stays cheap, and Pinocchio,
# CasADi and the solvers load only when something needs them.
_EXPORTS = {
    "PinholeCamera": "camera", "constraints_for": "constraints",
    "Controller": "controllers", "Param": "controllers", "StepInfo": "controllers",
    "available_controllers": "controllers", "make_controller": "controllers",
    "InsufficientFeatures": "errors", "ParameterError": "errors", "ProblemError": "errors",
    "SolverError": "errors", "VservoError": "errors", "Metrics": "metrics",
    "Problem": "problem", "load_problem": "problem", "problem_from_dict": "problem",
    "Measurement": "sensing", "Sensor": "sensing", "simulate": "simulate",
    "ServoContext": "state", "ServoState": "state", "Trajectory": "trajectory",
}

def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vservo")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0.0.0"


def __getattr__(name: str) -> Any:
    if name == "__version__":  # read from the installed metadata on first use (importlib.metadata costs ~60 ms)
        value: Any = _version()
        globals()[name] = value
        return value
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vservo' has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


class _Package(types.ModuleType):
    """The package's module type: ``vservo.simulate`` is the function, although ``vservo.simulate`` is also
    the name of the module that defines it (importing that module binds it on the package, which
    would hide the function now that the package no longer imports it up front)."""

    @property
    def simulate(self) -> Any:
        from .simulate import simulate

        return simulate

    @simulate.setter
    def simulate(self, value: Any) -> None:
        pass  # the import system binding the submodule: the function stays


sys.modules[__name__].__class__ = _Package


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = ["Controller", "InsufficientFeatures", "Measurement", "Metrics", "Param", "ParameterError", "PinholeCamera",
           "Problem", "ProblemError", "Sensor", "ServoContext", "ServoState", "SolverError", "StepInfo", "Trajectory",
           "VservoError", "__version__", "available_controllers", "constraints_for", "load_problem", "make_controller",
           "problem_from_dict", "simulate"]
