"""The package's floors (issue 15, docs/architecture.md): every import points down or sideways,
no module imports itself round a circle, and imports of the package's own modules sit at the
top of the file, except in the command layer, which loads a command's library when the
command runs (so `pldt-bench --help` does not import torch)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import import_graph  # noqa: E402


def picture() -> dict[str, object]:
    return import_graph.summary(import_graph.scan(ROOT / "pldt_bench"))


def test_every_room_has_a_floor_and_no_arrow_runs_back_up() -> None:
    s = picture()
    assert s["unplaced_rooms"] == [], "add the new room to FLOORS in tools/import_graph.py"
    assert s["arrows_back_up"] == []


def test_no_import_circles() -> None:
    assert picture()["circles"] == []


# Imports of own modules that stay inside a function outside the command layer, and why.
LAZY_ON_PURPOSE = {
    # the behaviour-policy network imports torch; listing or verifying datasets must not
    "pldt_bench.data.generate": "data.policy (torch) only when a recipe runs a policy",
}


def test_own_imports_inside_functions_only_in_the_command_layer() -> None:
    sites = picture()["lazy_own_import_sites"]
    assert isinstance(sites, list)
    outside = [
        s
        for s in sites
        if not s.startswith("pldt_bench.cli") and s.split(":")[0] not in LAZY_ON_PURPOSE
    ]
    assert outside == []


def test_the_tool_finds_a_circle_and_an_arrow_up(tmp_path: Path) -> None:
    pkg = tmp_path / "pldt_bench"
    (pkg / "data").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "data" / "__init__.py").write_text("")
    (pkg / "data" / "a.py").write_text("from pldt_bench.data import b\n")
    (pkg / "data" / "b.py").write_text("def f():\n    from pldt_bench.data import a\n")
    (pkg / "paths.py").write_text("from pldt_bench.data import a\n")  # floor 0 -> floor 3
    s = import_graph.summary(import_graph.scan(pkg))
    assert s["circles"] == ["pldt_bench.data.a <-> pldt_bench.data.b"]
    assert s["arrows_back_up"] == ["paths -> data"]
    assert s["lazy_own_import_sites"] == ["pldt_bench.data.b:2"]
