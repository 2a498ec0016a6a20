"""The 3D replay page in headless Chromium: it loads without console errors or network requests, the
scene holds the robot's links, the slider moves the run; screenshots are kept beside the pages."""

from __future__ import annotations

import base64
import json
import shutil
import tempfile
import time
from pathlib import Path

import pytest

import vservo
from test_browser import DevTools, _chromium, _page_ws, _start_chromium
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
        errors, requests = [], []
        for ev in dt.events:
            m, p = ev.get("method"), ev.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                errors.append(f"console.{p['type']}: {p.get('args')}")
            elif m == "Runtime.exceptionThrown":
                errors.append(f"exception: {p.get('exceptionDetails', {})}")
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                errors.append(f"log: {p['entry'].get('text')}")
            elif m == "Network.requestWillBeSent":
                requests.append(p["request"]["url"])
        dt.close()
        return {"state": state, "errors": errors, "requests": requests}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except Exception:  # noqa: BLE001
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)


@pytest.fixture(scope="module")
def chromium_available() -> str:
    exe = _chromium()
    if exe is None:
        pytest.skip("Chromium is not installed (apt-get install chromium): the browser test needs /usr/bin/chromium")
    pytest.importorskip("websocket", reason="websocket-client is not installed (pip install -e '.[test]')")
    return exe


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


def test_replay_of_a_file_without_the_problem_is_a_clear_error(tmp_path, capsys):
    import numpy as np

    bad = tmp_path / "compact.npz"
    np.savez(bad, t=np.zeros(3))
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "compact.npz" in err and "Trajectory.save" in err
    assert main(["replay", str(tmp_path / "missing.npz")]) == 2
