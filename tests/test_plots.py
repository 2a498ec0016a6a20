"""The plotting module: styles, robust limits, joint zoom, figures as objects, no backend switch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

import vservo
from vservo.cli import main
from vservo.plots import DPI, FIGURE_KINDS, problem_figures, run_curves, save, style
from vservo.plots.panels import joint_view, robust_range, shows_retreat

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rotz_runs():
    p = vservo.load_problem(ROOT / "problems/seed/rotz-180.toml", {"sim.t_max": 1.5})
    return p, [vservo.simulate(p, vservo.make_controller(c)) for c in ("ibvs", "partitioned")]


@pytest.fixture(scope="module")
def panda_run():
    p = vservo.load_problem(ROOT / "problems/arms/panda-rotz.toml", {"sim.t_max": 0.4})
    return vservo.simulate(p, vservo.make_controller("partitioned"))


def test_styles_are_fixed_distinct_and_deterministic():
    five = [style(c) for c in ("ibvs", "partitioned", "pbvs", "qp", "mpc")]
    assert len({s.color for s in five}) == 5 and len({str(s.linestyle) for s in five}) == 5
    assert style("my-controller") == style("my-controller")
    code = "from vservo.plots import style; print(style('my-controller'))"
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "PYTHONHASHSEED": "123"}
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert other.stdout.strip() == repr(style("my-controller"))


def test_importing_and_plotting_never_switch_the_backend(tmp_path):
    code = ("import matplotlib; b = matplotlib.get_backend(); import vservo.plots, vservo.report.figures, "
            "vservo.sweep.summary, vservo.replay; import vservo; "
            "p = vservo.load_problem('problems/seed/rotz-90.toml', {'sim.t_max': 0.2}); "
            "f = vservo.simulate(p, vservo.make_controller('ibvs')).plot(); "
            "print(b, matplotlib.get_backend(), type(f).__name__)")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "MPLBACKEND": "svg"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    assert out.stdout.split() == ["svg", "svg", "Figure"]


def test_robust_range_leaves_a_diverged_run_off_scale():
    t = np.linspace(0, 1, 50)
    series = {"a": np.sin(t), "b": np.cos(t), "c": -7000 * t}
    lo, hi, off = robust_range(series, {"a": "converged", "b": "timeout", "c": "diverged"})
    assert off == {"c"} and -0.2 < lo < 0 and 1 < hi < 1.2
    # an exploding run that is not labelled diverged is left out by its peak
    lo, hi, off = robust_range(series, {"a": "converged", "b": "timeout", "c": "timeout"})
    assert off == {"c"}
    lo, hi, off = robust_range({"c": -7000 * t}, {"c": "diverged"})  # alone, it is shown as it is
    assert off == set() and lo < -7000


def test_joint_view_zooms_to_the_range_used_and_shows_a_near_limit():
    lo, hi = joint_view(0.0, 0.5, [-2.9, 2.9])
    assert -0.2 < lo < 0 and 0.5 < hi < 0.7  # far limits stay out of view
    lo, hi = joint_view(2.0, 2.8, [-2.9, 2.9])
    assert lo < 2.0 and hi > 2.9  # a limit the joint runs into is in view


def test_free_figures_robust_limits_and_retreat_panel(rotz_runs):
    problem, (ibvs, part) = rotz_runs
    assert ibvs.status == "diverged"
    runs = [run_curves(ibvs), run_curves(part)]
    figs = problem_figures(problem, runs)
    assert list(figs) == ["image", "error", "camera", "velocity"]
    vz = figs["velocity"].axes[2]
    assert vz.get_title().startswith("v_z")
    lo, hi = vz.get_ylim()
    assert hi - lo < 1.0  # the diverged run (|v_z| in the thousands) does not flatten the axis
    labels = [t.get_text() for t in figs["velocity"].legends[0].get_texts()]
    assert "ibvs (diverged, off scale)" in labels
    assert len(figs["camera"].axes) == 2  # ibvs retreats: 3D path + retreat panel
    only_part = problem_figures(problem, [run_curves(part)])
    assert not shows_retreat([run_curves(part)]) and len(only_part["camera"].axes) == 1


def test_figures_are_written_at_twice_the_resolution(rotz_runs, tmp_path):
    problem, (_, part) = rotz_runs
    fig = problem_figures(problem, [run_curves(part)])["error"]
    path = save(fig, tmp_path / "e.png")
    w, h = fig.get_size_inches()
    assert Image.open(path).size == (round(w * DPI), round(h * DPI)) and DPI == 160


def test_trajectory_plot_repr_dataframe_and_html(panda_run):
    fig = panda_run.plot()
    assert isinstance(fig, Figure)
    titles = {ax.get_title() for ax in fig.axes}
    assert {"panda_joint1", "panda_joint7", "v_z (m/s)"} <= titles  # the joint panel on an arm
    r = repr(panda_run)
    assert len(r) < 200 and "panda-rotz" in r and "partitioned" in r
    df = panda_run.to_dataframe()
    assert len(df) == len(panda_run.t) and df["t"].iloc[-1] == panda_run.t[-1]
    assert np.isnan(df["twist_vz"].iloc[-1]) and np.isfinite(df["twist_vz"].iloc[0])
    assert "q_panda_joint1" in df and "max_error_px" in df
    html = panda_run._repr_html_()
    assert "final_error_px" in html and "<table>" in html
    assert "panda" in panda_run.problem._repr_html_()


def test_cli_plot_draws_the_report_panels_of_one_arm_run(tmp_path, capsys):
    out = tmp_path / "run.png"
    assert main(["run", str(ROOT / "problems/arms/panda-rotz.toml"), "-c", "pbvs", "--plot", str(out)]) == 0
    w, h = Image.open(out).size
    assert w > 1500 and h > 1.3 * w  # image/error, camera, twist, and the joints' rows
    assert set(FIGURE_KINDS) == {"image", "error", "camera", "velocity", "joints"}


def test_runs_without_data_still_give_every_panel():
    from vservo.plots import RunCurves

    problem = vservo.load_problem(ROOT / "problems/arms/panda-rotz.toml")
    figs = problem_figures(problem, [RunCurves("ibvs", "", "error", None), RunCurves("x-law", "", "error", None)])
    assert list(figs) == list(FIGURE_KINDS)
    assert any("no trajectory" in t.get_text() for t in figs["error"].axes[0].texts)
