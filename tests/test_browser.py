"""The comparison report in a real browser: headless Chromium driven over the DevTools protocol.

Opens index.html from file://, checks that every image loaded (naturalWidth > 0) and that the console
logged no error, and saves a screenshot. Skipped (with the reason) only where Chromium is absent.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from test_report import build_small_report

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage")


def page_problems(events: list[dict]) -> tuple[list[str], list[str]]:
    """(console errors, exceptions and error logs; URLs requested) from a page's DevTools events."""
    errors, requests = [], []
    for ev in events:
        m, p = ev.get("method"), ev.get("params", {})
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            errors.append(f"console.{p['type']}: {p.get('args')}")
        elif m == "Runtime.exceptionThrown":
            errors.append(f"exception: {p.get('exceptionDetails', {}).get('text')}")
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            errors.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        elif m == "Network.requestWillBeSent":
            requests.append(p["request"]["url"])
    return errors, requests


def _chromium() -> str | None:
    for path in CHROMIUM_CANDIDATES:
        if Path(path).is_file():
            return path
    return shutil.which("chromium")


class DevTools:
    """A minimal Chrome DevTools protocol client over one page's websocket."""

    def __init__(self, ws_url: str) -> None:
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=30, suppress_origin=True)
        self.next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        mid = self.next_id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_event(self, method: str, timeout: float = 30.0) -> dict:
        end = time.monotonic() + timeout
        for ev in self.events:
            if ev.get("method") == method:
                return ev
        while time.monotonic() < end:
            msg = json.loads(self.ws.recv())
            self.events.append(msg)
            if msg.get("method") == method:
                return msg
        raise TimeoutError(method)

    def drain(self, seconds: float) -> None:
        """Collect the events that arrive within ``seconds``."""
        import websocket

        self.ws.settimeout(0.2)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                self.events.append(json.loads(self.ws.recv()))
            except websocket.WebSocketTimeoutException:
                continue
        self.ws.settimeout(30)

    def close(self) -> None:
        self.ws.close()


def _start_chromium(exe: str, profile: Path) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([exe, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
                             "--window-size=1400,1000", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    port_file = profile / "DevToolsActivePort"
    end = time.monotonic() + 60
    while time.monotonic() < end:
        if port_file.is_file() and port_file.read_text().strip():
            return proc, int(port_file.read_text().split()[0])
        if proc.poll() is not None:
            raise RuntimeError(f"chromium exited with code {proc.returncode}")
        time.sleep(0.1)
    proc.kill()
    raise TimeoutError("chromium did not open its DevTools port")


def _page_ws(port: int) -> str:
    end = time.monotonic() + 30
    while time.monotonic() < end:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        if pages:
            return pages[0]["webSocketDebuggerUrl"]
        time.sleep(0.2)
    raise TimeoutError("no page target")


def open_in_chromium(html: Path, screenshot: Path) -> dict:
    """Load ``html`` in headless Chromium; returns images, console errors and the page title."""
    exe = _chromium()
    assert exe is not None
    profile = screenshot.parent / "chromium-profile"
    profile.mkdir(parents=True, exist_ok=True)
    proc, port = _start_chromium(exe, profile)
    try:
        dt = DevTools(_page_ws(port))
        for domain in ("Page", "Runtime", "Log"):
            dt.call(f"{domain}.enable")
        dt.call("Emulation.setDeviceMetricsOverride", width=1400, height=1000, deviceScaleFactor=1, mobile=False)
        dt.call("Page.navigate", url=html.resolve().as_uri())
        dt.wait_event("Page.loadEventFired", timeout=60)
        dt.drain(0.5)  # late console messages and failed-resource logs
        images = json.loads(dt.call("Runtime.evaluate", expression=(
            "JSON.stringify(Array.from(document.images).map(i => ({src: i.getAttribute('src'), "
            "complete: i.complete, w: i.naturalWidth, h: i.naturalHeight})))"), returnByValue=True)["result"]["value"])
        title = dt.call("Runtime.evaluate", expression="document.title", returnByValue=True)["result"]["value"]
        shot = dt.call("Page.captureScreenshot", format="png")
        screenshot.write_bytes(base64.b64decode(shot["data"]))
        errors, _ = page_problems(dt.events)
        dt.close()
        return {"images": images, "errors": errors, "title": title}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()



@pytest.fixture(scope="session")
def report(tmp_path_factory) -> dict:
    """The small report of test_report (built once per session)."""
    return build_small_report(tmp_path_factory.getbasetemp())


@pytest.mark.slow
def test_report_loads_in_chromium(chromium_available, report, tmp_path):
    out = report["out"]
    shot = tmp_path / "report.png"
    res = open_in_chromium(out / "index.html", shot)
    print(f"screenshot: {shot}")
    assert res["title"].startswith("vservo comparison")
    assert res["images"], "the report has no images"
    expected = {p.relative_to(out).as_posix() for p in (out / "figures").rglob("*.png")}
    assert {i["src"] for i in res["images"]} == expected
    broken = [i["src"] for i in res["images"] if not (i["complete"] and i["w"] > 0)]
    assert not broken, f"images that did not load: {broken}"
    assert not res["errors"], f"console errors: {res['errors']}"
    assert shot.stat().st_size > 10_000  # a real rendering, not an empty page


@pytest.mark.slow
def test_broken_image_is_detected(chromium_available, tmp_path):
    """The check above can fail: a page with a missing image shows naturalWidth 0 and a console error."""
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><head><meta charset="utf-8"><title>t</title></head>'
                    '<body><img src="missing.png" alt="x"></body></html>')
    res = open_in_chromium(page, tmp_path / "broken.png")
    assert res["images"] == [{"src": "missing.png", "complete": True, "w": 0, "h": 0}]
    assert any("missing.png" in e or "ERR_FILE_NOT_FOUND" in e for e in res["errors"]), res["errors"]
