"""The 3D replay page in headless Chromium: it loads without console errors or network requests, the
scene holds the robot's links, the slider moves the run; screenshots are kept beside the pages."""

from __future__ import annotations

import base64
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

import vservo
from test_browser import DevTools, _chromium, _page_ws, _start_chromium, assert_fits, page_fits, page_problems
from vservo.cli import main
from vservo.replay import write_replay

ROOT = Path(__file__).resolve().parents[1]


def open_replay(html: Path, screenshot: Path, frame: int | None = None) -> dict:
    """Load a replay page; wait until the player is ready; return its state, errors and requests."""
    exe = _chromium()
    assert exe is not None
    screenshot.parent.mkdir(parents=True, exist_ok=True)
    profile = Path(tempfile.mkdtemp(prefix="vservo-chromium-"))  # never inside the report's folder
    proc, port = _start_chromium(exe, profile)
    try:
        dt = DevTools(_page_ws(port))
        for domain in ("Page", "Runtime", "Log", "Network"):
            dt.call(f"{domain}.enable")
        dt.call("Emulation.setDeviceMetricsOverride", width=1400, height=900, deviceScaleFactor=1, mobile=False)
        dt.call("Page.navigate", url=html.resolve().as_uri())
        dt.wait_event("Page.loadEventFired", timeout=60)
        state = None
        end = time.monotonic() + 30
        while time.monotonic() < end:
            res = dt.call("Runtime.evaluate", returnByValue=True, expression=(
                "window.vservoReplay && window.vservoReplay.ready ? JSON.stringify({links: vservoReplay.links, "
                "skeleton: vservoReplay.skeleton, frames: vservoReplay.frames, triangles: vservoReplay.draw()}) "
                ": null"))
            if res["result"].get("value"):
                state = json.loads(res["result"]["value"])
                break
            time.sleep(0.2)
        if frame is not None and state is not None:
            js = f"vservoReplay.state.playing = false; vservoReplay.setFrame({frame}); vservoReplay.draw()"
            dt.call("Runtime.evaluate", expression=js)
            state["frame"] = dt.call("Runtime.evaluate", returnByValue=True, expression=(
                "[vservoReplay.state.frame, document.getElementById('slider').value, "
                "document.getElementById('time').textContent]"))["result"]["value"]
        dt.drain(0.3)
        shot = dt.call("Page.captureScreenshot", format="png")
        screenshot.write_bytes(base64.b64decode(shot["data"]))
        errors, requests = page_problems(dt.events)
        dt.close()
        return {"state": state, "errors": errors, "requests": requests}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except Exception:  # noqa: BLE001
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)



@pytest.mark.slow
def test_arm_replay_page_holds_the_links_and_plays(chromium_available, tmp_path):
    import example_robot_data as erd

    problem = vservo.load_problem(ROOT / "problems/arms/panda-rotz.toml", {"sim.t_max": 1.0})
    traj = vservo.simulate(problem, vservo.make_controller("partitioned"))
    npz = tmp_path / "run.npz"
    traj.save(npz)
    page = tmp_path / "runs" / "replay.html"
    assert main(["replay", str(npz), "--out", str(page)]) == 0  # the command line, from the .npz alone
    size = page.stat().st_size
    assert 20_000 < size < 250_000, size
    text = page.read_text()
    assert "http://" not in text.replace("http://www.w3.org", "") and "https://" not in text
    res = open_replay(page, tmp_path / "screenshots" / "replay-panda.png", frame=10)
    assert not res["errors"], res["errors"]
    assert all(u.startswith(("file://", "data:", "blob:")) for u in res["requests"]), res["requests"]
    state = res["state"]
    assert state is not None, "the player never became ready"
    links = [g.name for g in erd.load("panda").visual_model.geometryObjects]
    assert state["links"] == links and len(links) >= 8  # every link of the robot, meshes included
    assert state["triangles"] > 2000  # the meshes were drawn
    assert 28 <= state["frames"] <= 32  # 30 frames per second of a 1 s run
    assert state["frame"][0] == 10 and state["frame"][1] == "10" and state["frame"][2].startswith("t = 0.3")
    assert (tmp_path / "screenshots" / "replay-panda.png").stat().st_size > 20_000


@pytest.mark.slow
def test_free_camera_replay_is_its_frustum_alone(chromium_available, tmp_path):
    problem = vservo.load_problem(ROOT / "problems/seed/rotz-90.toml", {"sim.t_max": 1.0})
    traj = vservo.simulate(problem, vservo.make_controller("ibvs"))
    page = write_replay(traj, tmp_path / "free.html")
    assert page.stat().st_size < 40_000
    res = open_replay(page, tmp_path / "replay-free.png")
    assert not res["errors"], res["errors"]
    assert res["state"]["links"] == [] and res["state"]["triangles"] == 0


FRAMED = "window.vservoReplay && vservoReplay.ready ? vservoReplay.framed() : null"


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["ibvs", "qp"])
def test_free_camera_replay_frames_the_whole_path(chromium_available, tmp_path, controller):
    """At 1400 and 1920 px the page does not scroll sideways and the view holds the target, the camera's
    pyramid at every frame and its whole path (ibvs: the retreat along the axis; qp: its sideways detour)."""
    problem = vservo.load_problem(ROOT / "problems/seed/rotz-90.toml")
    traj = vservo.simulate(problem, vservo.make_controller(controller))
    page = write_replay(traj, tmp_path / "free.html")
    zoomed = ("window.vservoReplay && vservoReplay.ready ? JSON.stringify([vservoReplay.framed(), "
              "(vservoReplay.view.dist /= 4, vservoReplay.framed()), (vservoReplay.view.dist *= 4, 0)]) : null")
    res = page_fits(page, tmp_path, f"replay-free-{controller}", height=900, expression=zoomed)
    print(f"screenshots: {tmp_path}")
    assert_fits(res)
    for w, r in res.items():
        whole, close_up, _ = json.loads(r["value"])
        assert whole == 1 and close_up < 0.9, (w, whole, close_up)  # the check sees a view that cuts the run
    path = traj.oMc[:, :3, 3]
    assert np.linalg.norm(path - path[0], axis=1).max() > 0.05  # a path worth framing


@pytest.mark.slow
def test_arm_replay_frames_the_arm_at_both_widths(chromium_available, tmp_path):
    problem = vservo.load_problem(ROOT / "problems/arms/panda-rotz.toml", {"sim.t_max": 1.0})
    traj = vservo.simulate(problem, vservo.make_controller("partitioned"))
    page = write_replay(traj, tmp_path / "panda.html")
    res = page_fits(page, tmp_path, "replay-panda", height=900, expression=FRAMED)
    print(f"screenshots: {tmp_path}")
    assert_fits(res)
    assert all(r["value"] == 1 for r in res.values()), {w: r["value"] for w, r in res.items()}


@pytest.mark.slow
def test_diverging_path_is_framed_where_it_starts_and_says_how_far(chromium_available, tmp_path):
    problem = vservo.load_problem(ROOT / "problems/seed/rotz-180.toml")
    traj = vservo.simulate(problem, vservo.make_controller("ibvs"))
    page = write_replay(traj, tmp_path / "far.html")
    res = page_fits(page, tmp_path, "replay-far", widths=(1400,), height=900,
                    expression="window.vservoReplay && vservoReplay.ready ? JSON.stringify([vservoReplay.framed(), "
                               "document.getElementById('far').textContent]) : null")
    framed, far = json.loads(res[1400]["value"])
    reach = np.linalg.norm(traj.oMc[:, :3, 3] - problem.target_points.mean(axis=0), axis=1).max()
    assert reach > 20, reach  # the classic law runs off on a 180 deg turn
    assert framed == 1 and "leaves the view" in far, far


def test_replay_of_a_file_without_the_problem_is_a_clear_error(tmp_path, capsys):
    import numpy as np

    bad = tmp_path / "compact.npz"
    np.savez(bad, t=np.zeros(3))
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "compact.npz" in err and "Trajectory.save" in err
    assert main(["replay", str(tmp_path / "missing.npz")]) == 2


def test_decimation_keeps_the_shape_within_the_budget():
    from vservo.replay import decimate

    # a finely tessellated sphere: 2 triangles per cell of a 60 x 120 latitude-longitude grid
    th, ph = np.meshgrid(np.linspace(0.01, np.pi - 0.01, 60), np.linspace(0, 2 * np.pi, 120, endpoint=False))
    v = np.column_stack([(np.sin(th) * np.cos(ph)).ravel(), (np.sin(th) * np.sin(ph)).ravel(), np.cos(th).ravel()])
    idx = np.arange(v.shape[0]).reshape(120, 60)
    a, b, c, d = idx[:, :-1], np.roll(idx, -1, 0)[:, :-1], idx[:, 1:], np.roll(idx, -1, 0)[:, 1:]
    f = np.vstack([np.column_stack([a.ravel(), b.ravel(), c.ravel()]), np.column_stack([b.ravel(), d.ravel(),
                                                                                      c.ravel()])])
    v2, f2 = decimate(v, f, 500)
    assert len(f) > 10_000 and 100 < len(f2) <= 500
    assert f2.max() < len(v2) and (np.abs(np.linalg.norm(v2, axis=1) - 1) < 0.1).all()  # still on the sphere


def _urdf_problem(tmp_path: Path):
    """The test arm of tests/data (no visual geometry): the replay shows its kinematic skeleton."""
    import pinocchio as pin

    from vservo.robots import ArmCamera

    urdf = ROOT / "tests" / "data" / "prismatic_arm.urdf"
    q0 = [0.0, 0.2, 0.0]
    oMc = ArmCamera.from_urdf(urdf, "camera_link").camera_pose(np.array(q0))
    square = np.array([[-0.05, -0.05, 0.6], [0.05, -0.05, 0.6], [0.05, 0.05, 0.6], [-0.05, 0.05, 0.6]])
    pts = (oMc.rotation @ square.T).T + oMc.translation
    text = ("[camera]\nwidth = 640\nheight = 480\nfx = 800.0\nfy = 800.0\n"
            f'[robot]\ntype = "urdf"\nurdf = "{urdf}"\ncamera_frame = "camera_link"\nq0 = {q0}\n'
            f"[target]\npoints = {np.round(pts, 6).tolist()}\n[goal]\nq = [0.2, 0.25, 0.1]\n"
            "[sim]\nt_max = 0.5\n")
    path = tmp_path / "urdf-arm.toml"
    path.write_text(text)
    assert pin is not None
    return vservo.load_problem(path)


@pytest.mark.slow
def test_arm_without_meshes_replays_its_skeleton(chromium_available, tmp_path):
    problem = _urdf_problem(tmp_path)
    traj = vservo.simulate(problem, vservo.make_controller("ibvs"))
    page = write_replay(traj, tmp_path / "urdf.html")
    res = open_replay(page, tmp_path / "replay-urdf.png", frame=5)
    assert not res["errors"], res["errors"]
    state = res["state"]
    assert state["links"] == [] and state["triangles"] == 0
    assert {"joint1", "slider", "joint3"} <= set(state["skeleton"])
