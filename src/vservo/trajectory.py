"""Trajectory: everything a closed-loop run recorded, and its metrics."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import ProblemError
from .metrics import STATUSES, Metrics, compute_metrics

if TYPE_CHECKING:
    from .problem import Problem

__all__ = ["STATUSES", "Trajectory", "TrajectoryFileError", "read_npz"]

# The arrays Trajectory.load needs (the others default as in the constructor).
LOAD_KEYS = ("t", "q", "oMc", "pixels", "measured_pixels", "depth", "depth_used", "qdot", "twist", "step_time_us",
             "status", "problem_data")


class TrajectoryFileError(ProblemError):
    """A saved run (.npz) cannot be read: names the file, the array (key) and what was expected."""


def read_npz(path: str | Path, required: tuple[str, ...] = (), what: str = "an .npz written by Trajectory.save "
             "(vservo run --save)") -> dict[str, np.ndarray]:
    """Every array of an .npz file, read eagerly and without pickles; ``required`` arrays must be there.

    Any defect (no such file, not a zip, a truncated or corrupt member, an object array) raises
    :class:`TrajectoryFileError` naming the file: numpy's, zipfile's and zlib's own exceptions never leak.
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryFileError(str(path), None, f"no such file (expected {what})")
    try:
        with np.load(path, allow_pickle=False) as data:
            names = list(data.files)
            arrays: dict[str, np.ndarray] = {}
            for k in names:
                try:
                    arrays[k] = data[k]
                except ValueError as exc:
                    if "pickle" in str(exc):  # an object array: never unpickled from a file vservo did not write
                        raise TrajectoryFileError(str(path), k, f"holds pickled Python objects, which vservo never "
                                                               f"loads from a file; expected {what}") from None
                    raise
    except TrajectoryFileError:
        raise
    except Exception as exc:  # noqa: BLE001 (zipfile, zlib, numpy and OS errors alike: the file is unusable)
        detail = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        if "pickle" in detail:  # numpy's guess for unknown bytes; never suggest unpickling them
            detail = "unknown bytes: neither a zip of arrays nor an array"
        raise TrajectoryFileError(str(path), None, f"not a readable .npz file ({detail}); expected {what}") from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise TrajectoryFileError(str(path), missing[0], f"missing array(s) {', '.join(missing)}; expected {what}")
    return arrays


def _json_field(arrays: dict[str, np.ndarray], key: str, path: Path) -> Any:
    try:
        return json.loads(str(arrays[key]))
    except (ValueError, TypeError):
        raise TrajectoryFileError(str(path), key, "expected a JSON text (as Trajectory.save writes)") from None


@dataclass
class Trajectory:
    """Samples k = 0..N of the state, and the N commands between them.

    State arrays have N+1 rows (the last is the state the run ended in); command arrays (``qdot``,
    ``twist``, ``step_time_us``, ``step_info``) have N rows, one per control step.
    """

    problem: Problem
    controller: str
    params: dict[str, Any]
    t: np.ndarray  # (N+1,)
    q: np.ndarray  # (N+1, nq)
    oMc: np.ndarray  # (N+1, 4, 4)
    pixels: np.ndarray  # (N+1, n, 2) true feature positions (NaN behind the camera)
    measured_pixels: np.ndarray  # (N, n, 2) what the controller was given
    depth: np.ndarray  # (N+1, n) true depths
    depth_used: np.ndarray  # (N, n) depths the controller used in L
    qdot: np.ndarray  # (N, nv) commanded by the controller
    twist: np.ndarray  # (N, 6) camera twist commanded (J(q_k) qdot), camera frame
    step_time_us: np.ndarray  # (N,)
    step_info: list[dict[str, Any]]  # (N,) active / relaxed constraints, failures
    status: str
    message: str = ""
    # What the plant did with the commands (docs/plant.md); default: executed as commanded.
    qdot_executed: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N, nv) mean velocity the robot executed over each period
    twist_executed: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N, 6) the camera twist it realised (J(q_k) qdot_executed)
    saturated: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N,) bool: the actuator scaled the command down
    perception_time_us: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__
    # (N, n, 2) the sensor's pixels of each step's own frame (before the latency buffer; NaN: not found)
    detected_pixels: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N,) the sensor's compute time of each step's frame
    # (N,) per step: the share of its robot periods in which the clip actuator changed the command, and the
    # largest change it made to a component relative to its velocity limit (docs/metrics.md)
    clipped: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__
    clip_excess: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__
    #: the controller's prediction span in seconds (the MPC's; None for the other controllers)
    lookahead_s: float | None = None
    _metrics: Metrics | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        n = len(self.qdot)
        if self.qdot_executed is None:
            self.qdot_executed = np.array(self.qdot, dtype=float)
        if self.twist_executed is None:
            self.twist_executed = np.array(self.twist, dtype=float)
        if self.saturated is None:
            self.saturated = np.zeros(n, dtype=bool)
        if self.perception_time_us is None:
            self.perception_time_us = np.zeros(n)
        if self.clipped is None:
            self.clipped = np.zeros(n)
        if self.clip_excess is None:
            self.clip_excess = np.zeros(n)
        if self.detected_pixels is None:
            self.detected_pixels = np.array(self.measured_pixels, dtype=float)

    @property
    def steps(self) -> int:
        return len(self.qdot)

    @property
    def camera_position(self) -> np.ndarray:
        return self.oMc[:, :3, 3]

    @property
    def error_px(self) -> np.ndarray:
        """(N+1, n) pixel distance of each feature to its goal."""
        return np.linalg.norm(self.pixels - self.problem.goal_pixels[None], axis=-1)

    @property
    def margins_px(self) -> np.ndarray:
        """(N+1, n) image margin of each feature (NaN behind the camera)."""
        return self.problem.camera.margins_px(self.pixels)

    @property
    def mean_depth(self) -> np.ndarray:
        return self.depth.mean(axis=1)

    @property
    def retreat_m(self) -> np.ndarray:
        """(N+1,) camera retreat (docs/conventions.md)."""
        return np.maximum(0.0, self.mean_depth - self.problem.retreat_reference_m)

    @property
    def metrics(self) -> Metrics:
        """The run-metrics contract (docs/metrics.md)."""
        if self._metrics is None:
            self._metrics = compute_metrics(self)
        return self._metrics

    def __repr__(self) -> str:
        from .notebook import trajectory_repr

        return trajectory_repr(self)

    def _repr_html_(self) -> str:
        from .notebook import trajectory_html

        return trajectory_html(self)

    def to_dataframe(self):  # -> pandas.DataFrame
        """One row per recorded state (k = 0..N), the command issued at step k beside it."""
        from .notebook import trajectory_dataframe

        return trajectory_dataframe(self)

    def plot(self):  # -> matplotlib.figure.Figure
        """Every panel the report draws for this run, in one Figure (the backend is never touched)."""
        from .plots import overview_figure, run_curves

        return overview_figure(self.problem, [run_curves(self)], title=f"{self.problem.name} / {self.controller}")

    def save(self, path: str | Path) -> None:
        """Write the arrays (and metrics as JSON) to an .npz file, atomically (a reader or a crash never
        leaves a half-written file)."""
        from .safety import atomic_path

        with atomic_path(path) as tmp:
            self._savez(tmp)

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """A run saved by :meth:`save`; the problem is rebuilt from the data stored in the file.

        A bad file (missing, not an .npz, corrupt, lacking an array, holding pickled objects) raises
        :class:`TrajectoryFileError` (a :class:`~vservo.errors.ProblemError`) naming the file and the array.
        """
        from .problem import problem_from_dict

        path = Path(path)
        a = read_npz(path, LOAD_KEYS)
        pdata = _json_field(a, "problem_data", path)
        ppath = str(a["problem_path"]) if "problem_path" in a else ""
        if not isinstance(pdata, dict):
            raise TrajectoryFileError(str(path), "problem_data", "expected the problem's table as JSON")
        try:
            problem = problem_from_dict(pdata, Path(ppath) if ppath else None,
                                        name=str(a["problem_name"]) if "problem_name" in a else None)
        except ProblemError as exc:
            raise TrajectoryFileError(str(path), "problem_data", f"the stored problem is invalid: {exc}") from None
        info = _json_field(a, "step_info", path) if "step_info" in a else [{} for _ in range(len(a["qdot"]))]
        params = _json_field(a, "params", path) if "params" in a else {}
        n, nv = len(a["qdot"]), problem.robot.nv
        if len(a["t"]) != n + 1 or a["q"].shape[:1] != (n + 1,) or a["oMc"].shape[1:] != (4, 4) or \
                a["qdot"].ndim != 2 or a["qdot"].shape[1] != nv:
            raise TrajectoryFileError(str(path), "qdot", f"array shapes do not fit together (t {a['t'].shape}, q "
                                                         f"{a['q'].shape}, qdot {a['qdot'].shape}, robot nv {nv})")
        traj = cls(problem=problem, controller=str(a["controller"]) if "controller" in a else "?",
                   params=params if isinstance(params, dict) else {}, t=a["t"], q=a["q"], oMc=a["oMc"],
                   pixels=a["pixels"], measured_pixels=a["measured_pixels"], depth=a["depth"],
                   depth_used=a["depth_used"], qdot=a["qdot"], twist=a["twist"], step_time_us=a["step_time_us"],
                   step_info=info if isinstance(info, list) else [], status=str(a["status"]),
                   message=str(a["message"]) if "message" in a else "")
        for k in ("qdot_executed", "twist_executed", "saturated", "perception_time_us", "detected_pixels"):
            if k in a:  # what the plant did (older files: as commanded, the constructor's default)
                setattr(traj, k, a[k])
        return traj

    def _savez(self, path: Path) -> None:
        np.savez_compressed(
            path, t=self.t, q=self.q, oMc=self.oMc, pixels=self.pixels, measured_pixels=self.measured_pixels,
            depth=self.depth, depth_used=self.depth_used, qdot=self.qdot, twist=self.twist,
            step_time_us=self.step_time_us, qdot_executed=self.qdot_executed, twist_executed=self.twist_executed,
            saturated=self.saturated, clipped=self.clipped, clip_excess=self.clip_excess,
            perception_time_us=self.perception_time_us,
            detected_pixels=self.detected_pixels, goal_pixels=self.problem.goal_pixels,
            error_px=self.error_px, margins_px=self.margins_px, retreat_m=self.retreat_m,
            status=np.array(self.status), message=np.array(self.message),
            metrics=np.array(json.dumps(self.metrics.to_dict())),
            step_info=np.array(json.dumps(self.step_info, default=_json_default)), **self._replay_fields())

    def _replay_fields(self) -> dict[str, Any]:
        """What ``vservo replay`` needs to rebuild the problem (and so the robot) from the .npz alone."""
        return {"controller": np.array(self.controller), "params": np.array(json.dumps(self.params, default=str)),
                "problem_name": np.array(self.problem.name),
                "problem_path": np.array(str(self.problem.path.resolve()) if self.problem.path else ""),
                "problem_data": np.array(json.dumps(self.problem.data, default=str))}


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)
