"""The comparison report in a real browser: headless Chromium driven over the DevTools protocol.

Opens index.html from file://, checks that every image loaded (naturalWidth > 0) and that the console
logged no error, and saves a screenshot. Skipped (with the reason) only where Chromium is absent.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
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


WIDTHS = (1400, 1920)
# The page's width against the viewport's (without its scrollbar), and any table box that scrolls inside.
FIT_JS = ("JSON.stringify({scroll: document.documentElement.scrollWidth, client: document.documentElement.clientWidth, "
          "inner: innerWidth, boxes: Array.from(document.querySelectorAll('div.table')).filter(d => d.scrollWidth > "
          "d.clientWidth + 1).map(d => (d.querySelector('table') || {}).dataset?.title || d.scrollWidth)})")


def page_fits(html: Path, folder: Path, name: str, widths: tuple[int, ...] = WIDTHS, height: int = 1000,
              scroll_to: tuple[int, ...] = (0,), expression: str | None = None) -> dict[int, dict]:
    """Load ``html`` at each viewport width: its widths (FIT_JS), the value of ``expression`` (if any), console
    errors, and screenshots ``<name>-<width>-<i>.png`` in ``folder`` after scrolling to each y of ``scroll_to``."""
    exe = _chromium()
    assert exe is not None
    folder.mkdir(parents=True, exist_ok=True)
    profile = Path(tempfile.mkdtemp(prefix="vservo-chromium-"))
    proc, port = _start_chromium(exe, profile)
    out: dict[int, dict] = {}
    try:
        dt = DevTools(_page_ws(port))
        for domain in ("Page", "Runtime", "Log"):
            dt.call(f"{domain}.enable")
        for w in widths:
            dt.call("Emulation.setDeviceMetricsOverride", width=w, height=height, deviceScaleFactor=1, mobile=False)
            dt.events.clear()
            dt.call("Page.navigate", url=html.resolve().as_uri())
            dt.wait_event("Page.loadEventFired", timeout=60)
            dt.drain(0.5)
            res = json.loads(dt.call("Runtime.evaluate", expression=FIT_JS, returnByValue=True)["result"]["value"])
            end = time.monotonic() + 30
            while expression is not None:  # null: not ready yet (the replay player starts asynchronously)
                got = dt.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"]
                res["value"] = got.get("value")
                if res["value"] is not None or time.monotonic() > end:
                    break
                time.sleep(0.2)
            res["shots"] = []
            for i, y in enumerate(scroll_to):
                dt.call("Runtime.evaluate", expression=f"window.scrollTo(0, {int(y)})")
                time.sleep(0.2)
                shot = folder / f"{name}-{w}-{i}.png"
                shot.write_bytes(base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"]))
                res["shots"].append(shot)
            res["errors"] = page_problems(dt.events)[0]
            out[w] = res
        dt.close()
        return out
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)


def assert_fits(res: dict[int, dict]) -> None:
    """No horizontal scrolling at any width: the page within the viewport, no table box scrolling inside."""
    for w, r in res.items():
        assert r["inner"] == w, r
        assert r["scroll"] <= r["client"], f"{w} px: the page is {r['scroll']} px wide ({r['client']} px visible)"
        assert not r["boxes"], f"{w} px: tables wider than the page: {r['boxes']}"
        assert not r["errors"], r["errors"]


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


@pytest.mark.slow
def test_report_fits_1400_and_1920(chromium_available, report, tmp_path):
    """The comparison report: no horizontal scrolling at 1400 and 1920 px; grouped table headers."""
    res = page_fits(report["out"] / "index.html", tmp_path, "report", scroll_to=(0, 2000, 3000))
    print(f"screenshots: {tmp_path}")
    assert_fits(res)
    html = (report["out"] / "index.html").read_text()
    assert '<th class="group" colspan="7">plant and perception, peak</th>' in html
    assert all(p.stat().st_size > 20_000 for r in res.values() for p in r["shots"])


@pytest.mark.slow
def test_sweep_summary_fits_1400_and_1920(chromium_available, tmp_path):
    """The sweep summary: grouped readable tables, the raw table as a download, no horizontal scrolling."""
    from test_sweep_figures import fake_results
    from vservo.sweep.summary import write_summary

    index = write_summary(fake_results(), tmp_path / "summary", title="s")
    page = index.read_text()
    assert '<a href="controllers.csv" download>' in page and "success rate (%)" in page
    assert "sgm_time_s" not in page and "visibility_violations" not in page  # no snake_case headers
    res = page_fits(index, tmp_path, "sweep", scroll_to=(0, 1200, 2400))
    print(f"screenshots: {tmp_path}")
    assert_fits(res)
    assert all(p.stat().st_size > 10_000 for r in res.values() for p in r["shots"])


@pytest.mark.slow
def test_too_wide_page_is_detected(chromium_available, tmp_path):
    """The fit check can fail: a 2000 px wide table scrolls the page at 1400 px but not at 2100 px."""
    page = tmp_path / "wide.html"
    page.write_text('<!DOCTYPE html><html><head><meta charset="utf-8"><title>t</title></head><body>'
                    '<table style="width:2000px"><tr><td>x</td></tr></table></body></html>')
    res = page_fits(page, tmp_path, "wide", widths=(1400, 2100))
    assert res[1400]["scroll"] > res[1400]["client"] and res[2100]["scroll"] <= res[2100]["client"]
    with pytest.raises(AssertionError, match="1400 px: the page is"):
        assert_fits(res)
