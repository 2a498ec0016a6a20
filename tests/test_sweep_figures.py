"""Sweep summary figures and page: per-problem breakdown, heatmaps, log axes, values as given, title."""

from __future__ import annotations

import numpy as np
import pandas as pd
from PIL import Image

from vservo.plots import style
from vservo.plots.sweep import fmt_value, is_log, plot_param
from vservo.sweep.summary import write_summary


def fake_results() -> pd.DataFrame:
    """A sweep's results table: 3 problems x 2 controllers x a logspace gain x 2 noise levels."""
    gains = list(np.logspace(np.log10(0.25), np.log10(4.0), 5))  # 1.9999999999999998 among them
    rows = []
    rng = np.random.default_rng(0)
    for p_i, problem in enumerate(("gans-rotz-030", "gans-rotz-120", "gans-rotz-180")):
        for c in ("ibvs", "partitioned"):
            for g in gains:
                for noise in (0.0, 0.5):
                    ok = c == "partitioned" or p_i < 2 - (g > 1)
                    rows.append({"run_key": f"{problem}-{c}-{g}-{noise}", "sweep": "retreat-vs-gain",
                                 "problem": problem, "controller": c, "status": "converged" if ok else "timeout",
                                 "converged": ok, "final_error_px": 0.3 if ok else 40.0,
                                 "max_retreat_m": 0.0 if c == "partitioned" else 0.1 * (p_i + 1) * g,
                                 "min_image_margin_px": 50.0, "time_to_converge_s": 2.0 / g if ok else None,
                                 "step_time_us_median": 30 + rng.random(), "step_time_us_p99": 80.0,
                                 "wall_time_s": 0.1, "vservo_version": "0.1.0", "error": None, "varied": {},
                                 "controller.gain": g, "sim.noise_px": noise})
    df = pd.DataFrame(rows)
    df.attrs["varied_keys"] = ["controller.gain", "sim.noise_px"]
    return df


def test_values_print_as_given():
    assert 1.9999999999999998 in list(np.logspace(np.log10(0.25), np.log10(4.0), 5))
    assert [fmt_value(v) for v in np.logspace(np.log10(0.25), np.log10(4.0), 5)] == ["0.25", "0.5", "1", "2", "4"]
    assert fmt_value(0.1 + 0.2) == "0.3" and fmt_value("osqp") == "osqp" and fmt_value(3) == "3"
    assert is_log([0.25, 0.5, 1.0, 2.0, 4.0], True) and not is_log([0.0, 0.5], True)


def test_summary_page_title_breakdown_heatmap_and_styles(tmp_path):
    df = fake_results()
    index = write_summary(df, tmp_path, title="s")
    page = index.read_text()
    assert "<title>retreat-vs-gain</title>" in page and "Sweep summary: retreat-vs-gain" in page
    assert "1.9999999999999998" not in page and "<th>2</th>" in page
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["heatmap-controller_gain--sim_noise_px.png", "param-controller_gain.png",
                    "param-sim_noise_px.png", "problems-controller_gain.png", "problems-sim_noise_px.png"]
    per = pd.read_csv(tmp_path / "problems-controller_gain.csv")
    ibvs = per[per["controller"] == "ibvs"]
    # not pooled: the 180 deg problem fails at every gain, the 30 deg one succeeds at every gain
    assert set(ibvs["problem"]) == {"gans-rotz-030", "gans-rotz-120", "gans-rotz-180"}
    assert (ibvs[ibvs["problem"] == "gans-rotz-180"]["success_rate"] == 0).all()
    assert (ibvs[ibvs["problem"] == "gans-rotz-030"]["success_rate"] == 1).all()
    for name in pngs:
        assert Image.open(tmp_path / name).size[0] > 400


def test_param_plot_uses_the_report_styles_and_a_log_axis(tmp_path):
    from matplotlib.figure import Figure

    import vservo.plots.sweep as ps

    captured: list[Figure] = []
    original = ps.save
    ps.save = lambda fig, path, dpi=100: (captured.append(fig), original(fig, path, dpi))[1]
    try:
        plot_param(fake_results(), "controller.gain", tmp_path)
    finally:
        ps.save = original
    ax = captured[0].axes[0]
    assert ax.get_xscale() == "log"
    assert [t.get_text() for t in ax.get_xticklabels()] == ["0.25", "0.5", "1", "2", "4"]
    colors = {line.get_label(): line.get_color() for line in ax.get_lines()}
    assert colors == {"ibvs": style("ibvs").color, "partitioned": style("partitioned").color}


def _contrast(a, b) -> float:
    from vservo.plots.sweep import relative_luminance

    la, lb = sorted((relative_luminance(a), relative_luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def test_heatmap_labels_contrast_with_their_cells(tmp_path):
    """Every number printed on a heatmap cell reaches WCAG's 4.5:1 against that cell (white on dark red,
    black on light green); the check fails for black on the dark red of a failing cell."""
    from matplotlib import colormaps
    from matplotlib.colors import to_rgb
    from matplotlib.figure import Figure

    import vservo.plots.sweep as ps

    captured: list[Figure] = []
    original = ps.save
    ps.save = lambda fig, path, dpi=100: (captured.append(fig), original(fig, path, dpi))[1]
    try:
        ps.plot_per_problem(fake_results(), "controller.gain", tmp_path)
        ps.plot_heatmap(fake_results(), "controller.gain", "sim.noise_px", tmp_path)
    finally:
        ps.save = original
    checked, colours = 0, set()
    for fig in captured:
        for ax in fig.axes:
            if not ax.images:
                continue  # the colour bar
            im = ax.images[0]
            grid = im.get_array()
            for text in ax.texts:
                x, y = text.get_position()
                cell = im.to_rgba(grid[int(round(y)), int(round(x))])
                assert _contrast(to_rgb(text.get_color()), cell) >= 4.5, (text.get_text(), text.get_color(), cell)
                colours.add(text.get_color())
                checked += 1
    assert checked >= 40 and colours == {"black", "white"}
    assert _contrast((0, 0, 0), colormaps["RdYlGn"](0.0)) < 4.5 < _contrast((1, 1, 1), colormaps["RdYlGn"](0.0))
    assert ps.label_color(colormaps["RdYlGn"](0.0)) == "white"
