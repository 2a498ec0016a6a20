"""What a reader sees of a report: replay links for every run, the animated image plane, and
screenshots in headless Chromium kept under the report's folder (``screenshots/``)."""

from __future__ import annotations

import base64
import json
import re
import shutil
import tempfile
import time
from pathlib import Path

import pytest

from test_browser import DevTools, _chromium, _page_ws, _start_chromium, assert_fits, page_fits
from test_replay_browser import open_replay
from test_report import build_small_report

ROOT = Path(__file__).resolve().parents[1]
STANDARD = ROOT / "reports" / "standard"
PERCEPTION = ROOT / "reports" / "perception"



@pytest.fixture(scope="session")
def report(tmp_path_factory) -> dict:
    return build_small_report(tmp_path_factory.getbasetemp())


def screenshot_report(index: Path, folder: Path, anchors: list[str]) -> dict:
    """Screenshots of the top of the page and of each anchored section; the animation state, console errors."""
    folder.mkdir(parents=True, exist_ok=True)
    profile = Path(tempfile.mkdtemp(prefix="vservo-chromium-"))  # never inside the report's folder
    proc, port = _start_chromium(_chromium(), profile)
    try:
        dt = DevTools(_page_ws(port))
        for domain in ("Page", "Runtime", "Log"):
            dt.call(f"{domain}.enable")
        dt.call("Emulation.setDeviceMetricsOverride", width=1400, height=1000, deviceScaleFactor=1, mobile=False)
        dt.call("Page.navigate", url=index.resolve().as_uri())
        dt.wait_event("Page.loadEventFired", timeout=60)
        dt.drain(0.5)
        shots = {}

        def shot(name: str) -> None:
            data = dt.call("Page.captureScreenshot", format="png")["data"]
            shots[name] = folder / f"{name}.png"
            shots[name].write_bytes(base64.b64decode(data))

        shot("report-top")
        for a in anchors:
            dt.call("Runtime.evaluate", expression=f"document.getElementById({json.dumps(a)}).scrollIntoView()")
            time.sleep(0.3)
            shot(f"report-{a}")
        anim = json.loads(dt.call("Runtime.evaluate", returnByValue=True, expression=(
            "JSON.stringify(Array.from(document.querySelectorAll('.anim')).map(b => ({id: b.id, "
            "frames: b.vservoAnim && b.vservoAnim.frames, panels: b.querySelectorAll('canvas').length})))"
        ))["result"]["value"])
        errors = [ev for ev in dt.events if ev.get("method") == "Runtime.exceptionThrown"
                  or (ev.get("method") == "Runtime.consoleAPICalled" and ev["params"].get("type") == "error")
                  or (ev.get("method") == "Log.entryAdded" and ev["params"]["entry"].get("level") == "error")]
        dt.close()
        return {"shots": shots, "anim": anim, "errors": errors}
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)


@pytest.mark.slow
def test_every_run_links_its_replay_and_each_problem_is_animated(report):
    out, result = report["out"], report["result"]
    html = (out / "index.html").read_text()
    for rec in result.records:
        page = out / "runs" / f"{rec['key']}.html"
        assert page.is_file() and rec.get("replay_error") is None, rec.get("replay_error")
        assert f'href="runs/{rec["key"]}.html"' in html
    sizes = [(out / "runs" / f"{r['key']}.html").stat().st_size for r in result.records
             if r["problem"] != "gans-rotz-045"]
    assert max(sizes) < 250_000  # arm pages: small enough to commit one per run
    assert len(re.findall(r'<div class="anim" id="anim-', html)) == 3
    assert html.count("<script>") == 1  # the one inline player, no external script


@pytest.mark.slow
def test_report_screenshots_and_animation_in_chromium(chromium_available, report):
    out, result = report["out"], report["result"]
    res = screenshot_report(out / "index.html", out / "screenshots", ["panda-rotz"])
    assert not res["errors"], res["errors"]
    assert [a["panels"] for a in res["anim"]] == [2, 2, 2] and all(a["frames"] >= 50 for a in res["anim"])
    assert all(p.stat().st_size > 20_000 for p in res["shots"].values())
    rec = next(r for r in result.records if r["problem"] == "panda-rotz")
    rep = open_replay(out / "runs" / f"{rec['key']}.html", out / "screenshots" / "replay-panda-rotz.png", frame=20)
    assert not rep["errors"] and len(rep["state"]["links"]) >= 8


@pytest.mark.slow
@pytest.mark.skipif(not (STANDARD / "index.html").is_file(), reason="reports/standard not built (make demo)")
def test_standard_report_screenshots(chromium_available):
    """Screenshots of the committed standard report and of one arm run's replay, kept beside it."""
    html = (STANDARD / "index.html").read_text()
    section = re.search(r'<article id="panda-rotz">(.*?)</article>', html, re.S)
    replays = re.findall(r'<a href="(runs/[0-9a-f]+\.html)">([a-z]+)</a>', section.group(1) if section else "")
    if not replays:
        pytest.skip("reports/standard has no replay pages (rebuild it with this version: make demo)")
    res = screenshot_report(STANDARD / "index.html", STANDARD / "screenshots", ["rotz-180", "panda-rotz"])
    assert not res["errors"], res["errors"]
    assert len(res["anim"]) >= 10
    for rel, controller in replays:
        if controller in ("ibvs", "qp"):
            shot = STANDARD / "screenshots" / f"replay-panda-rotz-{controller}.png"
            rep = open_replay(STANDARD / rel, shot, frame=45)
            assert not rep["errors"] and len(rep["state"]["links"]) >= 8


@pytest.mark.slow
@pytest.mark.skipif(not (PERCEPTION / "results.csv").is_file(), reason="reports/perception not built")
def test_widest_tables_fit_1400_and_1920(chromium_available, tmp_path):
    """The tables of the committed perception report (135 runs, the longest problem names, the ideal vs
    rendered tables) rendered into a page of their own: no horizontal scrolling at 1400 and 1920 px."""
    import pandas as pd

    from vservo.report.html import render_html
    from vservo.report.tables import (
        failures_table,
        metadata,
        perception_tables,
        perception_variants,
        runs_table,
        summary_tables,
    )

    df = pd.read_csv(PERCEPTION / "results.csv").assign(t_max=10.0)  # t_max: only the penalty, not the layout
    recs = [{k: None if isinstance(v, float) and v != v else v for k, v in r.items()} for r in df.to_dict("records")]
    controllers = list(dict.fromkeys(df["controller"]))
    problems = list(dict.fromkeys(zip(df["problem_hash"], df["problem"], strict=True)))
    modes = [(h, n, "rendered" if n.endswith(("-rendered", "-harsh")) else "ideal") for h, n in problems]
    perception = perception_tables(recs, controllers, perception_variants(modes))
    assert perception and max(len(n) for _, n in problems) >= 25
    sections = [{"name": n, "anchor": n, "description": "", "tags": [], "file": "", "figures": [],
                 "table": runs_table([r for r in recs if r["problem_hash"] == h], title=f"Runs of {n}")}
                for h, n in problems]
    page = tmp_path / "index.html"
    page.write_text(render_html("widest tables", metadata({}), summary_tables(df, controllers),
                                [runs_table(recs), failures_table(recs)], sections, perception))
    res = page_fits(page, tmp_path, "tables", scroll_to=(0, 1250, 2500))
    print(f"screenshots: {tmp_path}")
    assert_fits(res)
