"""The twin report: per problem and controller the kinematic-vs-twin table and three camera frames."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from test_twin_support import cv2, small_problem
from vservo.cli import main
from vservo.twin.page import write_twin_report

pytestmark = pytest.mark.slow


@pytest.mark.usefixtures("offscreen_gl")
def test_report_has_the_difference_table_and_three_frames_per_run(tmp_path) -> None:
    problems = [small_problem("ur5-approach", **{"sim.t_max": 0.4})]  # short: both plants time out
    out = tmp_path / "twin"
    comparisons = write_twin_report(out, problems, ["ibvs", "qp"], gain=2.0)
    assert [(c.problem, c.controller) for c in comparisons] == [("ur5-approach", "ibvs"), ("ur5-approach", "qp")]
    page = (out / "index.html").read_text()
    readme = (out / "README.md").read_text()
    rows = re.findall(r"<tr><td>ur5-approach</td><td>(\w+)</td>(.*?)</tr>", page)
    assert [r[0] for r in rows] == ["ibvs", "qp"]
    for header in ("status", "t converge s", "peak |q̇| rad/s", "tracking max rad/s", "tracking rms rad/s"):
        assert header in page and header.replace("|", "\\|") in readme  # escaped in the Markdown table
    metrics = json.loads((out / "metrics.json").read_text())
    for c, m in zip(comparisons, metrics, strict=True):
        cells = re.findall(r"<td[^>]*>([^<]*)</td>", dict(rows)[c.controller])
        assert cells[:2] == ["timeout", "timeout"]  # status, kinematic | twin
        assert cells[4:6] == [f"{m['peak_joint_speed_kinematic']:.3f}", f"{m['peak_joint_speed_twin']:.3f}"]
        assert m["tracking_error_max_twin"] > m["tracking_error_max_kinematic"]
        n = len(c.twin.trajectory.t)
        steps = [0, n // 2, n - 1]
        assert m["frame_steps"] == steps
        srcs = re.findall(rf'<img src="(frames/ur5-approach-{c.controller}-\d{{4}}\.png)"', page)
        assert srcs == [f"frames/ur5-approach-{c.controller}-{s:04d}.png" for s in steps]
        for src in srcs:
            assert f"]({src})" in readme
            img = cv2.imread(str(out / src))
            assert img is not None and img.shape == (240, 320, 3)
        first, last = (cv2.imread(str(out / s)) for s in (srcs[0], srcs[-1]))
        assert not np.array_equal(first, last)  # the camera moved between the first and last frame


@pytest.mark.usefixtures("offscreen_gl")
def test_twin_report_command_writes_the_folder(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    problem = tmp_path / "short.toml"
    from test_twin_support import ROOT

    problem.write_text((ROOT / "problems" / "twin" / "panda-look-down.toml").read_text()
                       .replace("t_max = 6.0", "t_max = 0.2"))
    out = tmp_path / "report"
    (out / "frames").mkdir(parents=True)
    (out / "frames" / "short-ibvs-9999.png").write_bytes(b"a former report's frame")
    assert main(["twin-report", str(problem), "--controllers", "ibvs", "--param", "gain=2.0", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} == {"index.html", "README.md", "metrics.json", "frames"}
    assert len(list((out / "frames").glob("short-ibvs-*.png"))) == 3  # the former report's frame removed
