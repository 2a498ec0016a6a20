"""Export vservo's free-camera MPC problem, step by step, for the acados peer benchmark (main venv).

    .venv/bin/python benchmarks/acados_peer/export.py [--horizons 10,20,40] [--steps 40]
        [--reference pose|image] [--free-inputs chart|twists] [--out benchmarks/acados_peer/data] [--repeat 5]

For each horizon N: runs vservo's ``mpc`` (rti=True, horizon=N, otherwise default parameters) in closed loop
on ``problems/seed/rotz-90.toml`` for ``--steps`` control periods, replays the recorded states through a fresh
controller whose ``optimizer.solve`` is wrapped (nothing in vservo is edited) and saves, per step, what the OCP
needs: the initial points P0 (3n), the warm start U vservo linearised at, the reference (N, 2n), the weights
(stage w, terminal P_T, input r), vservo's solution U and its first input u0, and vservo's stage rows at P0
(to check acados' row expressions). Then times ``ibvs`` and vservo's ``mpc-rti`` at that horizon on the same
states (``vservo.bench.time_controllers``, interleaved in blocks) and stores their medians.
Writes ``<out>/rotz90_<reference>_N<N>.npz`` (``free_inputs = "twists"``: the inputs are the body twists of every
stage, the points the state) or ``<out>/rotz90_<reference>_chart_N<N>.npz`` (``"chart"``, vservo's default: the
inputs are the rates of the camera's exponential coordinates about its pose now, ``controllers/mpc/free_chart.py``;
P0 is then the parameter of the OCP, its state the chart's coordinates, zero at the start).
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import time
from pathlib import Path

import casadi as cs
import numpy as np

from vservo.bench import time_controllers
from vservo.controllers import make_controller
from vservo.problem import load_problem
from vservo.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
PROBLEM = ROOT / "problems" / "seed" / "rotz-90.toml"


def data_name(reference: str, free_inputs: str, N: int) -> str:
    """The export's file name (the twists' keeps the name it had before the chart)."""
    return f"rotz90_{reference}{'_chart' if free_inputs == 'chart' else ''}_N{N}.npz"


def solve_times(problem, params: dict, states: list, repeat: int) -> tuple[float, float]:  # noqa: ANN001
    """Medians (µs) of vservo's SQP step alone (``optimizer.solve``: linearise, QP, update) and of its whole
    ``step`` in the same loop, over ``repeat`` replays of ``states`` by a fresh controller: the part of the step
    that acados' solve stands for (the rest is the state from pixels, the pose estimate, the reference, the
    weights and the final projection, which acados' step leaves out)."""
    solve_ns: list[int] = []
    step_ns: list[int] = []
    gc.disable()
    try:
        for _ in range(repeat):
            c = make_controller("mpc", **params)
            c.reset(problem)
            orig = c.optimizer.solve

            def timed(*args, _orig=orig, **kwargs):  # noqa: ANN002, ANN003, ANN202
                t0 = time.perf_counter_ns()
                out = _orig(*args, **kwargs)
                solve_ns.append(time.perf_counter_ns() - t0)
                return out

            c.optimizer.solve = timed
            for s in states:
                t0 = time.perf_counter_ns()
                c.step(*s)
                step_ns.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    return float(np.median(solve_ns)) / 1e3, float(np.median(step_ns)) / 1e3


def export(N: int, steps: int, reference: str, out: Path, repeat: int, free_inputs: str = "chart") -> dict:
    problem = load_problem(PROBLEM)
    params = {"rti": True, "horizon": N, "reference": reference, "free_inputs": free_inputs}
    head = 6 if free_inputs == "chart" else 0  # the chart's coordinates come first in the model's parameters
    traj = simulate(problem, make_controller("mpc", **params), t_max=steps * problem.sim.dt)
    n_steps = min(steps, len(traj.measured_pixels))
    states = [(traj.measured_pixels[k], traj.q[k], traj.depth[k]) for k in range(n_steps)]

    c = make_controller("mpc", **params)
    c.reset(problem)
    rec: list[dict] = []
    orig = c.optimizer.solve

    def capture(U, P, ref, weights, rate_bounds=None):  # noqa: ANN001, ANN202
        rec.append({"U_ws": U.copy(), "P": np.array(P, dtype=float), "ref": np.array(ref, dtype=float),
                    "w": float(weights.stage), "PT": np.array(weights.terminal, dtype=float),
                    "r": float(weights.input)})
        info = orig(U, P, ref, weights, rate_bounds)
        rec[-1]["U_sol"] = U.copy()
        rec[-1]["active"] = list(info.active)
        return info

    c.optimizer.solve = capture  # instance attribute: the controller calls self.optimizer.solve
    u_sent = np.array([c.step(*s) for s in states])
    # the replay is the closed loop: same commands as the simulated run
    replay_err = float(np.max(np.abs(u_sent - traj.qdot[:n_steps])))

    rows = c.model.rows
    xy_s, Z_s = cs.SX.sym("xy", 2 * rows.n), cs.SX.sym("Z", rows.n)
    u_s, c_s = cs.SX.sym("u", 6), cs.SX.sym("c", rows.nc)
    g_fun = cs.Function("g", [xy_s, Z_s], [rows.stage(cs.SX.zeros(rows.nq), u_s, xy_s, Z_s, c_s)])

    def rows_at(P: np.ndarray) -> np.ndarray:
        Pc = P[head:head + 3 * rows.n].reshape(rows.n, 3)
        return np.asarray(g_fun((Pc[:, :2] / Pc[:, 2:3]).ravel(), Pc[:, 2])).ravel()

    view = next(con for con in c.constraints if con.name == "view_angle")
    cam = problem.camera

    # timings on the same states, interleaved block by block
    t = time_controllers(problem, {"ibvs": ("ibvs", {}), "mpc-rti": ("mpc", params)}, states, repeat=repeat)
    solve_us, step_us = solve_times(problem, params, states, repeat)

    data = {
        "N": N, "dt": c.dt, "Tp": c.Tp, "n": rows.n, "free_inputs": free_inputs,
        "P0": np.array([r["P"][head:head + 3 * rows.n] for r in rec]),
        "U_ws": np.array([r["U_ws"] for r in rec]),
        "U_sol": np.array([r["U_sol"] for r in rec]),
        "u0": np.array([r["U_sol"][0] for r in rec]),
        "u_sent": u_sent,
        "ref": np.array([r["ref"] for r in rec]),
        "w": np.array([r["w"] for r in rec]),
        "PT": np.array([r["PT"] for r in rec]),
        "r": np.array([r["r"] for r in rec]),
        "g_P0": np.array([rows_at(r["P"]) for r in rec]),
        "g_lo": rows.g_lo, "g_hi": rows.g_hi,
        "row_names": np.array(rows.row_names),
        "view_tri": np.array(view.tri), "view_sign": view.sign, "view_cos_max": view.cos_max,
        "cam": np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height]),
        "ibvs_median_us": t["ibvs"]["median_us"], "vservo_rti_median_us": t["mpc-rti"]["median_us"],
        "vservo_solve_median_us": solve_us, "vservo_step_median_us(solve loop)": step_us,
        "timings_json": json.dumps(t),
        "active_json": json.dumps([r["active"] for r in rec]),
    }
    out.mkdir(parents=True, exist_ok=True)
    path = out / data_name(reference, free_inputs, N)
    np.savez(path, **data)
    n_active = sum(bool(r["active"]) for r in rec)
    return {"N": N, "Tp": c.Tp, "steps": len(rec), "replay_max_err": replay_err, "steps_with_active_rows": n_active,
            "ibvs_median_us": t["ibvs"]["median_us"], "vservo_rti_median_us": t["mpc-rti"]["median_us"],
            "ratio": t["mpc-rti"]["median_us"] / t["ibvs"]["median_us"], "vservo_solve_median_us": solve_us,
            "solve_ratio": solve_us / t["ibvs"]["median_us"], "vservo_step_median_us(solve loop)": step_us,
            "file": str(path)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizons", default="10,20,40")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--reference", default="pose", choices=("pose", "image"))
    ap.add_argument("--free-inputs", default="chart", choices=("chart", "twists"))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "data")
    a = ap.parse_args()
    print(json.dumps({"machine": platform.processor() or platform.machine(), "python": platform.python_version()}))
    for N in (int(h) for h in a.horizons.split(",")):
        print(json.dumps(export(N, a.steps, a.reference, a.out, a.repeat, a.free_inputs)))


if __name__ == "__main__":
    main()
