"""The report's "Ideal vs rendered perception" tables (issue 12.5): pairing, numbers, and absence."""

from __future__ import annotations

import math

import pytest

from vservo.report.html import render_html
from vservo.report.markdown import render_markdown
from vservo.report.tables import (
    PENALTY_FACTOR,
    TIME_SHIFT_S,
    perception_tables,
    perception_variants,
    problem_variants,
    shifted_geometric_mean,
)
from vservo.suites import load_suite, suite_files, suite_overrides

PROBLEMS = [("h-a", "rotz-90", "ideal"), ("h-a-r", "rotz-90-rendered", "rendered"),
            ("h-a-h", "rotz-90-harsh", "rendered"),
            ("h-b", "gans", "ideal"), ("h-b-r", "gans-rendered", "rendered"),
            ("h-c", "lonely", "ideal"), ("h-d", "other-rendered", "rendered")]


def rec(h: str, name: str, controller: str, status: str, t: float | None, *, converged: bool | None = None,
        det: float = 0.0, missing: int = 0) -> dict:
    ok = status == "converged" if converged is None else converged
    return {"problem_hash": h, "problem": name, "controller": controller, "status": status, "converged": ok,
            "time_to_converge_s": t, "t_max": 10.0, "detection_error_px_p99": det, "frames_missing": missing}


RECORDS = [
    rec("h-a", "rotz-90", "ibvs", "converged", 2.0), rec("h-a-r", "rotz-90-rendered", "ibvs", "converged", 3.0,
                                                        det=0.4, missing=0),
    rec("h-a-h", "rotz-90-harsh", "ibvs", "feature_lost", None, det=2.0, missing=10),
    rec("h-b", "gans", "ibvs", "converged", 1.0), rec("h-b-r", "gans-rendered", "ibvs", "converged", 1.5, det=0.2),
    rec("h-a", "rotz-90", "qp", "converged", 4.0), rec("h-a-r", "rotz-90-rendered", "qp", "converged", 4.0,
                                                      converged=False, det=0.6, missing=3),
    rec("h-a-h", "rotz-90-harsh", "qp", "converged", 5.0, det=1.0, missing=1),
    rec("h-c", "lonely", "qp", "converged", 1.0), rec("h-d", "other-rendered", "qp", "timeout", None),
]


def test_variants_pair_rendered_problems_with_the_ideal_case_they_render():
    v = perception_variants(PROBLEMS)
    assert v == {"h-a": ("rotz-90", "ideal"), "h-a-r": ("rotz-90", "rendered"), "h-a-h": ("rotz-90", "harsh"),
                 "h-b": ("gans", "ideal"), "h-b-r": ("gans", "rendered")}
    # the longest ideal name wins; an ideal problem named like a variant is not one
    v = perception_variants([("1", "a", "ideal"), ("2", "a-b", "ideal"), ("3", "a-b-rendered", "rendered")])
    assert v == {"2": ("a-b", "ideal"), "3": ("a-b", "rendered")}
    assert perception_variants([("1", "a", "ideal"), ("2", "a-rendered", "ideal")]) == {}


def test_summary_table_counts_each_variant_over_the_cases_compared_in_all():
    summary, side = perception_tables(RECORDS, ["ibvs", "qp"], perception_variants(PROBLEMS))
    assert summary.title == "Ideal vs rendered, per controller"  # (the section itself is "... perception")
    assert summary.columns[:5] == ["controller", "ideal: success", "ideal: time to converge, sgm (s)",
                                   "ideal: detection error p99 (px)", "ideal: frames missing"]
    assert [c.split(":")[0] for c in summary.columns[1::4]] == ["ideal", "rendered", "harsh"]
    assert "the same 1 case(s)" in summary.note  # only rotz-90 has all three variants
    ibvs, qp = summary.rows
    penalty = PENALTY_FACTOR * 10.0
    assert ibvs == ["ibvs", "1/1", f"{2.0:.2f}", "0.00", "0", "1/1", "3.00", "0.40", "0",
                    "0/1", f"{penalty:.2f}", "2.00", "10"]
    # converged but a bound violated: not a success, penalised
    assert qp[5:9] == ["0/1", f"{penalty:.2f}", "0.60", "3"]
    assert qp[9:] == ["1/1", "5.00", "1.00", "1"]
    assert float(qp[2]) == pytest.approx(shifted_geometric_mean([4.0], TIME_SHIFT_S), abs=5e-3)
    assert not math.isnan(float(qp[2]))


def test_side_by_side_table_per_case_and_controller():
    _, side = perception_tables(RECORDS, ["ibvs", "qp"], perception_variants(PROBLEMS))
    assert side.columns == ["case", "controller", "ideal", "rendered", "harsh"]
    rows = {(r[0], r[1]): r[2:] for r in side.rows}
    assert rows[("rotz-90", "ibvs")] == ["ok 2.00 s", "ok 3.00 s", "feature_lost"]
    assert rows[("rotz-90", "qp")] == ["ok 4.00 s", "converged, bound violated", "ok 5.00 s"]
    assert rows[("gans", "ibvs")] == ["ok 1.00 s", "ok 1.50 s", "—"]
    assert ("gans", "qp") not in rows  # never run
    assert side.row_classes == ["fail", "fail", ""]  # lost a success under rendered perception: marked


def test_a_report_without_rendered_variants_has_no_such_table():
    ideal_only = [p for p in PROBLEMS if p[2] == "ideal"]
    assert perception_tables(RECORDS, ["ibvs", "qp"], perception_variants(ideal_only)) == []
    for text in (render_html("t", [], [], [], [], []), render_markdown("t", [], [], [], [], [])):
        assert "Ideal vs rendered" not in text
    assert render_html("t", [], [], [], []) == render_html("t", [], [], [], [], [])
    tables = perception_tables(RECORDS, ["ibvs", "qp"], perception_variants(PROBLEMS))
    html, md = render_html("t", [], [], [], [], tables), render_markdown("t", [], [], [], [], tables)
    assert '<section id="perception"><h2>Ideal vs rendered perception</h2>' in html
    assert "## Ideal vs rendered perception" in md and "| rotz-90 | ibvs | ok 2.00 s | ok 3.00 s | feature_lost |" in md


def test_the_standard_suite_has_no_variants_and_perception_compare_pairs_every_case():
    assert problem_variants(load_suite("standard")) == {}
    problems = load_suite("perception-compare")
    v = problem_variants(problems)
    assert len(problems) == len(v) == 3 * len(suite_files("standard"))
    labels = {}
    for case, label in v.values():
        labels.setdefault(case, set()).add(label)
    assert all(s == {"ideal", "rendered", "harsh"} for s in labels.values())
    # the standard suite's physical limits apply to all three, so they differ in perception only
    own = {p.name: ov for p, ov in suite_overrides("perception-compare").items()}
    std = {p.name: ov for p, ov in suite_overrides("standard").items()}
    for p in suite_files("perception-compare"):
        case = next(c for c in std if p.name in (c, c.replace(".toml", "-rendered.toml"),
                                                 c.replace(".toml", "-harsh.toml")))
        assert own[p.name] == std[case]
