"""vservo: constrained, optimisation-centred visual servoing.

Load a problem, build a controller, simulate, read the metrics::

    import vservo
    problem = vservo.load_problem("problems/seed/rotz-90.toml")
    traj = vservo.simulate(problem, vservo.make_controller("ibvs", gain=1.0))
    print(traj.metrics.status, traj.metrics.max_retreat_m)
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from .camera import PinholeCamera
from .controllers import Controller, available_controllers, make_controller
from .errors import ParameterError, ProblemError, SolverError, VservoError
from .metrics import Metrics
from .problem import Problem, load_problem
from .simulate import simulate
from .trajectory import Trajectory

try:
    __version__ = version("vservo")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"

__all__ = ["Controller", "Metrics", "ParameterError", "PinholeCamera", "Problem", "ProblemError", "SolverError",
           "Trajectory", "VservoError", "__version__", "available_controllers", "load_problem", "make_controller",
           "simulate"]
