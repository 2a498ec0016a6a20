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

from importlib.metadata import PackageNotFoundError, version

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

try:
    __version__ = version("vservo")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"

__all__ = ["Controller", "InsufficientFeatures", "Measurement", "Metrics", "Param", "ParameterError", "PinholeCamera",
           "Problem", "ProblemError", "Sensor", "ServoContext", "ServoState", "SolverError", "StepInfo", "Trajectory",
           "VservoError", "__version__", "available_controllers", "constraints_for", "load_problem", "make_controller",
           "problem_from_dict", "simulate"]
