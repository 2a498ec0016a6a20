"""The house's floors: no module of vservo is in an import cycle (imports inside functions count, those
only for type checking do not), and starting the command line or importing the package loads nothing heavy.

The layers themselves are pyproject.toml's import-linter contracts, which `make test` runs (lint-imports).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "pinocchio", "casadi", "scipy", "pandas", "matplotlib", "cv2", "numba", "mujoco", "dask",
         "distributed", "pydantic", "qpsolvers")


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child)))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        out.append(sorted(component))
    return out


def test_no_module_is_in_an_import_cycle() -> None:
    graph = grimp.build_graph("vservo", exclude_type_checking_imports=True, cache_dir=None)
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = grimp.ImportGraph()
    for name in ("p", "p.a", "p.b", "p.c"):
        graph.add_module(name)
    graph.add_import(importer="p.a", imported="p.b")
    graph.add_import(importer="p.b", imported="p.a")
    graph.add_import(importer="p.c", imported="p.a")
    assert _cycles(graph) == [["p.a", "p.b"]]


@pytest.mark.parametrize("code", ["import vservo", "from vservo.cli import build_parser; build_parser('')",
                                  "import vservo; vservo.__version__"])
def test_startup_imports_nothing_heavy(code: str) -> None:
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(m for m in sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True)
    loaded = set(json.loads(out.stdout.splitlines()[-1]))
    assert not [m for m in HEAVY if m in loaded]


def test_help_and_version_answer() -> None:
    for args, expected in ((["--help"], "compare"), (["--version"], "vservo ")):
        out = subprocess.run([sys.executable, "-m", "vservo", *args], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert expected in out.stdout


def test_every_listed_command_is_the_one_its_module_registers() -> None:
    """`vservo --help` lists the extension commands from a table; each module must register that command."""
    import argparse
    import importlib

    from vservo.cli import _EXTENSIONS

    for name, (module, help_text) in _EXTENSIONS.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).add_parser(sub)
        assert name in sub.choices, (module, name)
        registered = {a.dest: a.help for a in sub._choices_actions}
        assert " ".join(registered[name].split()) == " ".join(help_text.split()), name
