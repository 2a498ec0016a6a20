"""The repository's own documentation: links resolve, every problem key and metric is documented,
and nothing points to the team's design notes outside the repository."""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Any

import pytest

from conftest import ROOT
from vservo.metrics import Metrics
from vservo.schema import schema_table
from vservo.schema_export import json_schema

DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")  # [text](target), images excluded
FENCE = re.compile(r"^```.*?^```", flags=re.S | re.M)
# Words that would point a reader to the design notes users never see.
OUTSIDE = ("DESIGN.md", "../shared", "shared/DESIGN", "DESIGN §")
SCANNED = ("src", "tests", "docs", "benchmarks", "examples", "problems")


def _prose(path: Path) -> str:
    """A Markdown page without its code blocks (a link inside one is not a link)."""
    return FENCE.sub("", path.read_text(encoding="utf-8"))


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {_slug(m) for m in re.findall(r"^#+ (.+)$", _prose(path), flags=re.M)}


def test_docs_pages_exist() -> None:
    names = {p.name for p in PAGES}
    assert {"architecture.md", "conventions.md", "problem-files.md", "plant.md", "perception.md",
            "metrics.md"} <= names, names


@pytest.mark.parametrize("page", [ROOT / "README.md", *PAGES], ids=lambda p: p.name)
def test_every_relative_link_resolves(page: Path) -> None:
    broken = []
    for target in LINK.findall(_prose(page)):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        if not dest.exists() or ROOT.resolve() not in dest.parents and dest != ROOT.resolve():
            broken.append(f"{target}: no such file in the repository")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert not broken, f"{page.name}: {broken}"


def _scanned_files() -> list[Path]:
    files = [ROOT / "README.md"]
    for folder in SCANNED:
        for dirpath, dirnames, filenames in os.walk(ROOT / folder):
            dirnames[:] = [d for d in dirnames if not d.startswith(".") and d != "__pycache__"]
            files += [Path(dirpath) / f for f in filenames
                      if f.endswith((".py", ".md", ".toml", ".json", ".ipynb", ".txt", ".html"))]
    return files


def test_nothing_points_to_the_design_notes_outside_the_repository() -> None:
    this = Path(__file__).resolve()
    hits = []
    for path in _scanned_files():
        if path.resolve() == this:  # the words this test looks for
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        for n, line in enumerate(text.splitlines(), 1):
            if any(word in line for word in OUTSIDE):
                hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not hits, "point to a page under docs/ instead:\n" + "\n".join(hits)


def _sections(page: Path) -> dict[str, str]:
    """The text under each `## \\`[section]\\`` heading of problem-files.md, and "" for the top-level keys."""
    text = page.read_text(encoding="utf-8")
    parts = re.split(r"^## (.+)$", text, flags=re.M)
    out = {}
    for heading, body in zip(parts[1::2], parts[2::2], strict=True):
        m = re.fullmatch(r"`\[(\w+)\]`", heading.strip())
        if m:
            out[m.group(1)] = body
        elif heading.strip() == "Top-level keys":
            out[""] = body
    return out


def test_every_problem_key_is_documented_in_its_section() -> None:
    page = DOCS / "problem-files.md"
    sections = _sections(page)
    missing = []
    for section, keys in schema_table().items():
        body = sections.get(section)
        if body is None:
            missing.append(f"no section for [{section}] (expected a heading ## `[{section}]`)")
            continue
        missing += [f"{section}.{key}" if section else key for key in keys if f"`{key}`" not in body]
    assert not missing, f"document in {page.relative_to(ROOT)}: {missing}"


def _property_names(node: Any) -> set[str]:
    """Every property name anywhere in a JSON Schema (nested tables such as poses included)."""
    names: set[str] = set()
    if isinstance(node, dict):
        names |= set(node.get("properties", {}))
        for value in node.values():
            names |= _property_names(value)
    elif isinstance(node, list):
        for value in node:
            names |= _property_names(value)
    return names


def test_every_json_schema_property_is_documented() -> None:
    names = _property_names(json_schema())
    assert {"xyz", "rpy_deg", "dt", "points"} <= names  # the walk reaches nested definitions
    text = (DOCS / "problem-files.md").read_text(encoding="utf-8")
    missing = sorted(n for n in names if f"`{n}`" not in text and f"`[{n}]`" not in text)  # a key or a section
    assert not missing, f"document in docs/problem-files.md: {missing}"


def test_every_metric_is_documented() -> None:
    text = (DOCS / "metrics.md").read_text(encoding="utf-8")
    rows = set(re.findall(r"^\| `(\w+)` \|", text, flags=re.M))
    missing = [f.name for f in dataclasses.fields(Metrics) if f.name not in rows]
    assert not missing, f"add a row to the key table of docs/metrics.md: {missing}"


def test_every_status_is_documented() -> None:
    from vservo.metrics import STATUSES

    text = (DOCS / "metrics.md").read_text(encoding="utf-8")
    missing = [s for s in STATUSES if f"| `{s}` |" not in text]
    assert not missing, missing


def test_slug_matches_github_anchors() -> None:
    assert _slug("The robot's limits") == "the-robots-limits"
    assert _slug("Controllers and `gain`") == "controllers-and-gain"
    assert _slug("Bounds: measured, never enforced") == "bounds-measured-never-enforced"
    assert _slug("`[plant]`") == "plant"


@pytest.mark.slow
def test_docs_python_examples_run(capsys: pytest.CaptureFixture[str]) -> None:
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        for page in PAGES:
            for block in re.findall(r"```python\n(.*?)```", page.read_text(encoding="utf-8"), flags=re.S):
                namespace: dict = {}
                exec(compile(block, str(page.name), "exec"), namespace)
                if "qdot" in namespace:
                    assert namespace["qdot"].shape == (namespace["problem"].robot.nv,)
    finally:
        os.chdir(cwd)
