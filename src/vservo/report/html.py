"""The HTML report (index.html): one self-contained page, styles inline, figures as PNG files beside it.

No external resource: the page works offline and from file://. Its only script is the image-plane
player (inline, see report/animation.py); each arm run links its 3D replay page under ``runs/``.
"""

from __future__ import annotations

from html import escape
from pathlib import Path
from typing import TYPE_CHECKING

from ..plots import SCALE
from .animation import ANIM_CSS, PLAYER_JS, animation_html, problem_extras
from .tables import Table
from .text import HOW_TO_READ, KNOWN_LIMITATIONS

if TYPE_CHECKING:
    from ..trajectory import Trajectory

__all__ = ["CSS", "html_table", "problem_extras", "render_html", "write_replay"]


def write_replay(traj_or_npz: Trajectory | str | Path, out_path: str | Path) -> Path:
    """The 3D replay page of one run (see :func:`vservo.replay.write_replay`); the report links it."""
    from ..replay import write_replay as _write

    return _write(traj_or_npz, out_path)

WIDE_COLUMNS = 20  # a table with more columns is set in a smaller font (table.wide)

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.5em auto; max-width: 1400px;
       padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; margin-top: 2em; } h3 { margin-top: 1.5em; }
div.table { max-width: 100%; overflow-x: auto; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.76em; }
table.wide { font-size: 0.7em; }  /* the runs tables' 24 columns within 1400 px */
th, td { border: 1px solid #ccc; padding: 2px 3px; text-align: right; }
td:first-child { min-width: 8.5em; }  /* problem names: one line unless long (they wrap at hyphens) */
th { background: #f0f0f0; font-weight: 600; vertical-align: bottom; }
th.group { background: #e4e8ee; text-align: center; }
td:first-child, td:nth-child(2), th:first-child { text-align: left; }
table.meta td { text-align: left; white-space: normal; }
table.meta td:first-child { font-weight: 600; white-space: nowrap; }
tr.fail td { background: #fdecea; } tr.ok td:nth-child(4) { color: #1a7f37; }
p.note { font-size: 0.8em; color: #555; max-width: 70em; }
nav ul { columns: 3; font-size: 0.9em; }
.figs { display: flex; flex-wrap: wrap; gap: 10px; }
figure { margin: 0; border: 1px solid #ddd; padding: 4px; background: #fff; }
figure img { display: block; max-width: 100%; height: auto; }
figcaption { font-size: 0.8em; color: #444; text-align: center; }
p.replays { font-size: 0.9em; }
""" + ANIM_CSS


def prefix_groups(columns: list[str]) -> tuple[list[tuple[str, int]], list[str]]:
    """Groups of consecutive columns named ``<group>: <name>`` (the perception tables), and the short names."""
    groups: list[tuple[str, int]] = []
    short = []
    for c in columns:
        label, sep, rest = c.partition(": ")
        label, name = (label, rest) if sep else ("", c)
        if groups and groups[-1][0] == label:
            groups[-1] = (label, groups[-1][1] + 1)
        else:
            groups.append((label, 1))
        short.append(name)
    return (groups, short) if any(label for label, _ in groups) else ([], list(columns))


def _head(t: Table) -> str:
    """The ``<thead>``: one row, or a row of group labels above the columns' short headers."""
    groups, short = (t.groups, t.short or list(t.columns)) if t.groups else prefix_groups(t.columns)
    if len(short) != len(t.columns) or (groups and sum(n for _, n in groups) != len(t.columns)):
        raise ValueError(f"table {t.title!r}: groups/short headers do not cover its {len(t.columns)} columns")

    def th(i: int, extra: str = "") -> str:
        tip = f' title="{escape(t.columns[i])}"' if short[i] != t.columns[i] else ""
        return f"<th{extra}{tip}>{escape(short[i])}</th>"

    if not groups:
        return "<thead><tr>" + "".join(th(i) for i in range(len(short))) + "</tr></thead>"
    top, below, i = [], [], 0
    for label, span in groups:
        if label:
            top.append(f'<th class="group" colspan="{span}">{escape(label)}</th>')
            below += [th(j, ' class="first"' if j == i else "") for j in range(i, i + span)]
        else:
            top += [th(j, ' rowspan="2"') for j in range(i, i + span)]
        i += span
    return f"<thead><tr>{''.join(top)}</tr><tr>{''.join(below)}</tr></thead>"


def html_table(t: Table, table_id: str = "") -> str:
    """A titled table (``<h3>`` title, ``<table>`` in a box that scrolls on a narrow screen, note)."""
    ident = f' id="{escape(table_id)}"' if table_id else ""
    body = []
    for i, row in enumerate(t.rows):
        cls = f' class="{t.row_classes[i]}"' if i < len(t.row_classes) and t.row_classes[i] else ""
        body.append(f"<tr{cls}>" + "".join(f"<td>{escape(str(c))}</td>" for c in row) + "</tr>")
    if not t.rows:
        body.append(f'<tr><td colspan="{len(t.columns)}">(none)</td></tr>')
    note = f'<p class="note">{escape(t.note)}</p>' if t.note else ""
    wide = ' class="wide"' if len(t.columns) > WIDE_COLUMNS else ""
    return (f"<h3>{escape(t.title)}</h3>\n<div class=\"table\"><table{ident}{wide} data-title=\"{escape(t.title)}\">"
            f"{_head(t)}\n<tbody>\n" + "\n".join(body) + f"\n</tbody></table></div>\n{note}\n")


def render_html(title: str, meta: list[tuple[str, str]], summary: list[Table], runs: list[Table],
                problems: list[dict], perception: list[Table] | None = None) -> str:
    """index.html text; ``perception``: the ideal-vs-rendered tables (a section after the summary, if any).

    ``problems``: dicts with name, anchor, description, file, tags, table, figures
    [(caption, relative path, width, height)] (pixel sizes; shown at 1/SCALE, sharp on HiDPI screens), and
    optionally replays [(controller, status, relative path)] and animation (see :func:`problem_extras`)."""
    parts = [f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
             f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
             f"<title>{escape(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n<h1>{escape(title)}</h1>\n"]
    parts.append('<section id="metadata"><h2>Metadata</h2>\n<table class="meta"><tbody>\n')
    parts += [f"<tr><td>{escape(k)}</td><td>{escape(v)}</td></tr>\n" for k, v in meta]
    parts.append("</tbody></table></section>\n")
    parts.append(f'<section id="how-to-read"><h2>How to read this report</h2>\n<p>{escape(HOW_TO_READ)}</p>'
                 "</section>\n")
    parts.append('<section id="summary"><h2>Summary</h2>\n')
    parts += [html_table(t, f"summary-{i}") for i, t in enumerate(summary)]
    if perception:
        parts.append('</section>\n<section id="perception"><h2>Ideal vs rendered perception</h2>\n')
        parts += [html_table(t, f"perception-{i}") for i, t in enumerate(perception)]
    parts.append('</section>\n<section id="runs"><h2>Runs</h2>\n')
    parts += [html_table(t, f"runs-{i}") for i, t in enumerate(runs)]
    parts.append('</section>\n<section id="problems"><h2>Problems</h2>\n<nav><ul>\n')
    parts += [f'<li><a href="#{escape(p["anchor"])}">{escape(p["name"])}</a></li>\n' for p in problems]
    parts.append("</ul></nav>\n")
    for p in problems:
        tags = ", ".join(p["tags"])
        parts.append(f'<article id="{escape(p["anchor"])}"><h3>{escape(p["name"])}</h3>\n'
                     f'<p>{escape(p["description"])}<br><small>file: <code>{escape(p["file"])}</code>'
                     f"{'; tags: ' + escape(tags) if tags else ''}</small></p>\n")
        parts.append(html_table(p["table"]))
        if p.get("replays"):
            links = " · ".join(f'<a href="{escape(rel)}">{escape(c)}</a> ({escape(st)})' for c, st, rel in p["replays"])
            parts.append(f'<p class="replays">3D replay of each run: {links}</p>\n')
        if p.get("animation"):
            parts.append("<p class=\"note\">The image plane, animated (the controllers side by side, one clock; "
                         "o start, x goal, grey: the margin band):</p>\n" + animation_html(p["animation"], p["anchor"]))
        parts.append('<div class="figs">\n')
        for caption, rel, w, h in p["figures"]:
            parts.append(f'<figure><img src="{escape(rel)}" alt="{escape(p["name"])}: {escape(caption)}" '
                         # pixel sizes halved: figures are drawn at SCALE x (sharp on HiDPI screens)
                         f'width="{w // SCALE}" height="{h // SCALE}">'
                         f'<figcaption>{escape(caption)}</figcaption></figure>\n')
        parts.append("</div></article>\n")
    parts.append('</section>\n<section id="limitations"><h2>Known limitations</h2>\n<ul>\n')
    parts += [f"<li>{escape(x)}</li>\n" for x in KNOWN_LIMITATIONS]
    parts.append("</ul></section>\n")
    if any(p.get("animation") for p in problems):
        parts.append(f"<script>{PLAYER_JS}</script>\n")
    parts.append("</body>\n</html>\n")
    return "".join(parts)
