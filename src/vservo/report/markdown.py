"""The Markdown report (README.md): the same tables as the HTML, each headed by a one-line title."""

from __future__ import annotations

from .tables import Table
from .text import HOW_TO_READ, KNOWN_LIMITATIONS


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def md_table(t: Table) -> str:
    """A GitHub-flavoured Markdown table headed by its title (and followed by its note)."""
    lines = [f"### {t.title}", "", "| " + " | ".join(_cell(c) for c in t.columns) + " |",
             "|" + "|".join("---" for _ in t.columns) + "|"]
    lines.extend("| " + " | ".join(_cell(c) for c in row) + " |" for row in t.rows)
    if not t.rows:
        lines.append("| " + " | ".join(["(none)"] + [""] * (len(t.columns) - 1)) + " |")
    if t.note:
        lines += ["", t.note]
    return "\n".join(lines) + "\n"


def render_markdown(title: str, meta: list[tuple[str, str]], summary: list[Table], runs: list[Table],
                    problems: list[dict], perception: list[Table] | None = None) -> str:
    """README.md text: metadata, how to read, tables, per-problem figures, known limitations;
    ``perception``: the ideal-vs-rendered tables (a section after the summary, if any)."""
    out = [f"# {title}", "", "## Metadata", "", "| key | value |", "|---|---|"]
    out += [f"| {_cell(k)} | {_cell(v)} |" for k, v in meta]
    out += ["", "## How to read this report", "", HOW_TO_READ, "", "## Summary", ""]
    out += [md_table(t) for t in summary]
    if perception:
        out += ["## Ideal vs rendered perception", ""]
        out += [md_table(t) for t in perception]
    out += ["## Runs", ""]
    out += [md_table(t) for t in runs]
    out += ["## Figures per problem", ""]
    for p in problems:
        out += [f"### {p['name']}", "", f"{p['description']} (`{p['file']}`)", ""]
        out += [f"![{p['name']}: {cap}]({rel})" for cap, rel in p["figures"]]
        out.append("")
    out += ["## Known limitations", ""]
    out += [f"- {x}" for x in KNOWN_LIMITATIONS]
    return "\n".join(out) + "\n"
