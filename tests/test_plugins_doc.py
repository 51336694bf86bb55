"""docs/plugins.md's worked example (issue 16 §5) is real code: extracted from the page, it
passes `agents check`, trains through the CLI and learns (its loss falls); and it stays short."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from pldt_bench.cli import main

DOC = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def _block(name: str) -> str:
    text = DOC.read_text()
    m = re.search(rf"<!-- example: {re.escape(name)} -->\n```\w+\n(.*?)```", text, re.S)
    assert m, f"docs/plugins.md lost its {name} block"
    return m.group(1)


def test_the_worked_example_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = _block("rvs.py")
    lines = [x for x in code.splitlines() if x.strip() and not x.strip().startswith(('"""', "#"))]
    assert len(lines) <= 60  # a page of code, not a copy of a shipped agent
    (tmp_path / "rvs.py").write_text(code)
    (tmp_path / "rvs.toml").write_text(_block("rvs.toml"))
    card = str(tmp_path / "rvs.toml")
    assert main(["agents", "check", card, "--steps", "5"]) == 0
    assert "0 failed" in capsys.readouterr().out

    from test_plugin_example import hopper_file

    data = hopper_file(tmp_path / "tiny.npz")
    run = tmp_path / "run"
    assert main(["train", "--agent", card, "--task", "hopper-medium", "--steps", "60",
                 "--eval-episodes", "2", "--eval-max-steps", "30", "--log-every", "20",
                 "--run-dir", str(run), "--dataset-file", str(data), "--set", "batch_size=64",
                 "--no-progress", "--json"]) == 0  # fmt: skip
    result = json.loads(capsys.readouterr().out)
    assert result["steps"] == 60 and len(result["final_eval"]["returns"]) == 2
    loss = [float(r.split(",")[3]) for r in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert loss[-1] < loss[0]
    # evaluate finds the task in the run dir: no --task needed.
    assert main(["evaluate", str(run), "--episodes", "1", "--eval-max-steps", "20", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["task_id"] == "hopper-medium"
