"""The README's quickstart excerpt (issue 16 §3, §7) is what a real `pldt-bench quickstart`
printed: docs/quickstart/output.txt is that run's output and docs/quickstart/results its
results store. The tables and verdicts re-rendered from the store by the current code must
equal the saved output, and the README's excerpt must be cut from it — so a change to the
rendering, the banner or the statistics fails here until the quickstart is re-run and the
README regenerated (see docs/quickstart/README.md)."""

from __future__ import annotations

from pathlib import Path

from pldt_bench.cli.run import QUICKSTART_BANNER, quickstart_text, readme_excerpt
from pldt_bench.results import ResultsStore
from pldt_bench.runner import load_suite

ROOT = Path(__file__).resolve().parents[1]
SAVED = ROOT / "docs" / "quickstart"


def _output() -> str:
    return (SAVED / "output.txt").read_text(encoding="utf-8")


def test_saved_output_is_what_the_code_renders_from_the_saved_results() -> None:
    store = ResultsStore(SAVED / "results")
    text = quickstart_text(store, load_suite("quickstart"))
    assert text in _output()


def test_readme_excerpt_is_cut_from_the_saved_output() -> None:
    excerpt = readme_excerpt(_output())
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert f"```\n{excerpt}\n```" in readme


def test_banner_and_verdicts_agree() -> None:
    out = _output()
    assert QUICKSTART_BANNER in out and "do not say which agent is better" in out
    verdicts = [x for x in out.splitlines() if x.startswith("- ") and "P(" in x]
    assert verdicts and all("too few runs to compare" in v for v in verdicts)
    assert " beats " not in out
