"""The static web leaderboard (issue 16 §2): self-contained pages (no URL leaves the folder),
sortable tables, the reported numbers in their own table, per-cell provenance, the figures;
and, in a real headless Chromium driven by playwright, the page loads with no console error,
sorting by a column works and every figure loads. The browser test is skipped, with the reason,
when playwright or a Chromium is not installed (`pip install -e .[browser]`,
`apt-get install chromium`)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from pldt_bench.cli import main
from pldt_bench.results import ResultsStore
from pldt_bench.runner import expand, load_suite

SUITE = """
name = "web"
description = "site test"
tasks = ["hopper-medium", "walker2d-medium"]
seeds = [0, 1, 2]
reference_agent = "pldt"

[budget]
steps = 100
eval_every = 50

[[agent]]
card = "pldt"

[[agent]]
card = "dt"

[[agent]]
card = "bc"
"""
# Final scores by (agent, task); the step-50 evaluation scores 10 less.
SCORES = {("pldt", "hopper-medium"): 50.0, ("dt", "hopper-medium"): 70.0,
          ("bc", "hopper-medium"): 60.0, ("pldt", "walker2d-medium"): 20.0,
          ("dt", "walker2d-medium"): 10.0, ("bc", "walker2d-medium"): 30.0}  # fmt: skip


@pytest.fixture()
def site(tmp_path: Path) -> Path:
    return _make_site(tmp_path)


def _make_site(tmp_path: Path, unfinished: str = "") -> Path:
    """The site of SUITE's results; the run ``unfinished`` (a key) stops before its end."""
    path = tmp_path / "web.toml"
    path.write_text(SUITE)
    store = ResultsStore(tmp_path / "results")
    for spec in expand(load_suite(path)):
        s = SCORES[(spec.agent_id, spec.task_id)] + 2 * spec.seed
        rf = store.run_file("web", spec.key)
        rf.write_header({"run": spec.key, "config_hash": spec.config_hash, "task": spec.task_id,
                         "dataset_checksum": "sha256:" + "cd" * 32, "git_revision": "abc123",
                         "config": {}, "train": {"steps": 100}})  # fmt: skip
        for step, v in ((50, s - 10), (100, s))[: 1 if spec.key == unfinished else 2]:
            rf.write_eval({"run": spec.key, "step": step, "steps": 100, "returns": [v],
                           "lengths": [5], "normalized": [v], "return_mean": v, "score": v,
                           "config_hash": spec.config_hash, "time": "2026-12-14T01:00:00Z"})  # fmt: skip
    out = tmp_path / "site"
    assert main(["leaderboard", str(path), "--results", str(store.root), "--out",
                 str(tmp_path / "md"), "--html", str(out), "--reps", "200"]) == 0  # fmt: skip
    return out


def test_site_is_self_contained_with_every_part(site: Path) -> None:
    page = (site / "web" / "index.html").read_text()
    assert (site / "index.html").read_text().count('href="web/index.html"') == 1
    # Nothing is fetched from anywhere: no http(s) URL in a src or href, no external script.
    assert not re.search(r'(src|href)="(https?:)?//', page)
    for name in ("learning_curves.png", "aggregates.png", "performance_profile.png"):
        assert f'src="{name}"' in page and (site / "web" / name).stat().st_size > 1000
    assert page.count('class="sortable') >= 5  # final, best, aggregates, improvement, budget…
    assert "Reported by others — not measured here" in page
    paper = page.split('id="reported-paper"')[1].split("</section>")[0]
    assert "69.4 [1]" in paper and "own numbers" in paper
    final = page.split('id="final"')[1].split("</section>")[0]
    assert "69.4" not in final  # the paper's numbers are never in a measured table
    # Each score cell carries its provenance.
    assert 'title="seeds 0, 1, 2; measured 2026-12-14; data cdcdcdcdcdcd; config ' in final
    # pldt loses every hopper run to dt and wins every walker2d run: P = 0.5 exactly, and the
    # rank test finds nothing (p = 1).
    assert ("pldt and dt not distinguishable: P(pldt &gt; dt) = 0.50, 95 % CI "
            "[0.50, 0.50]; exact rank test p = 1, above 0.05") in page  # fmt: skip


def test_an_average_over_unfinished_cells_says_partial(tmp_path: Path) -> None:
    page = (_make_site(tmp_path, "bc/walker2d-medium/seed2") / "web" / "index.html").read_text()
    final = page.split('id="final"')[1].split("</section>")[0]
    rows = {r.split("</td>")[0].rsplit(">", 1)[-1]: r for r in final.split("<tr>")[2:]}
    assert "(partial)" in rows["bc"] and "(2/3 seeds)" in rows["bc"]
    assert "(partial)" not in rows["pldt"] + rows["dt"]


def _chromium() -> str:
    pytest.importorskip(
        "playwright.sync_api", reason="playwright not installed: pip install -e .[browser]"
    )
    exe = (
        shutil.which("chromium")
        or shutil.which("chromium-browser")
        or shutil.which("google-chrome")
    )
    if exe is None:
        pytest.skip("no Chromium on PATH (Debian: apt-get install chromium)")
    return exe


def test_site_in_a_headless_browser(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    exe = _chromium()
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: errors.append(f"failed {r.url}"))
            page.goto((site / "web" / "index.html").as_uri(), wait_until="load")
            # Every figure loaded (a broken image has naturalWidth 0).
            widths = page.eval_on_selector_all(
                "img", "xs => xs.map(x => x.complete && x.naturalWidth)"
            )
            assert len(widths) == 3 and all(w and w > 100 for w in widths), widths

            def agents() -> list[str]:
                return page.eval_on_selector_all(
                    "#final tbody tr", "rs => rs.map(r => r.cells[0].textContent)"
                )

            assert agents() == ["pldt", "dt", "bc"]  # the suite's order
            header = page.locator("#final thead th", has_text="hopper-medium")
            header.click()  # highest first
            assert agents() == ["dt", "bc", "pldt"]
            assert header.get_attribute("aria-sort") == "descending"
            header.click()
            assert agents() == ["pldt", "bc", "dt"]
            page.locator("#final thead th", has_text="walker2d-medium").click()
            assert agents() == ["bc", "pldt", "dt"]
            # The provenance of a cell is its hover text; the table of all of them expands.
            cell = page.locator("#final tbody tr", has_text="bc").locator("td").nth(1)
            assert "seeds 0, 1, 2" in str(cell.get_attribute("title"))
            page.locator("#provenance summary").click()
            assert page.locator("#provenance table").is_visible()
        finally:
            browser.close()
    assert errors == []
    with capsys.disabled():
        print(f"\nbrowser: {Path(exe).name} loaded the page, 3 images loaded "
              f"(widths {widths}), sort clicked 3 times, console clean")  # fmt: skip
