# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # vservo in a notebook: a real-robot loop, a comparison, a sweep
#
# Plotting never touches the matplotlib backend: every figure is a `matplotlib.figure.Figure`,
# which Jupyter displays inline (with `%matplotlib inline`). Runs and problems display as small cards.

# %%
# %matplotlib inline
from pathlib import Path

import pandas as pd

import vservo
from vservo.plots import plot_run

ROOT = Path.cwd() if (Path.cwd() / "problems").is_dir() else Path.cwd().parent
problem = vservo.load_problem(ROOT / "problems/arms/panda-rotz.toml")
problem

# %% [markdown]
# ## The real-robot loop
# On a robot you own the loop: measure the pixels, give them to the controller with the joint
# configuration, send the joint velocities it returns. Here the "robot" is the Pinocchio model and the
# "camera" a projection of the target; swap in your driver and your detector.

# %%
import numpy as np

controller = vservo.make_controller("pbvs", gain=1.0)
controller.reset(problem)
q, dt = problem.q0.copy(), problem.sim.dt
cam = problem.camera
for step in range(800):
    oMc = problem.robot.camera_pose(q)  # your robot's forward kinematics (or its driver)
    pixels = cam.to_pixels(cam.project(oMc, problem.target_points).xy)  # your detector
    depths = cam.transform(oMc, problem.target_points)[:, 2]
    error = np.abs(pixels - problem.goal_pixels).max()
    if error < problem.sim.tol_px:
        break
    qdot = controller.step(pixels, q, depths)  # joint velocities to send
    q = problem.robot.integrate(q, qdot, dt)
print(f"{step} steps ({step * dt:.2f} s), final error {error:.2f} px")

# %% [markdown]
# ## A comparison: the classic laws on a rotation about the optical axis

# %%
rotz = vservo.load_problem(ROOT / "problems/seed/rotz-90.toml", {"sim.t_max": 4.0})
runs = [vservo.simulate(rotz, vservo.make_controller(name)) for name in ("ibvs", "partitioned", "pbvs")]
runs

# %%
pd.DataFrame([r.metrics.to_dict() for r in runs]).set_index("controller")[
    ["status", "time_to_converge_s", "max_retreat_m", "final_error_px", "camera_path_m"]]

# %%
runs[1]  # one run, as a card

# %%
runs[1].to_dataframe().head()  # one row per recorded step

# %%
plot_run(runs)  # the report's panels, the controllers overlaid

# %% [markdown]
# ## A sweep: retreat against the gain

# %%
from vservo import sweep

spec = {"sweep": {"name": "notebook-gain", "problems": [str(ROOT / "problems/seed/rotz-90.toml")],
                  "controllers": ["ibvs", "partitioned"]},
        "grid": {"controller.gain": [0.5, 1.0, 2.0], "sim.t_max": [3.0]}}
results = sweep.run(spec, workers=1, progress=False)
results.pivot_table(index="controller.gain", columns="controller", values="max_retreat_m")
