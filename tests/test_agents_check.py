"""`pldt-bench agents check` (issue 16 §4): the shipped example passes every check; an agent
that builds a layer outside `seeded()` is caught (same seed, different weights) and the report
names the cause; a card that does not load is one line, exit code 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from pldt_bench.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "my_agent"


def example_variant(tmp_path: Path, module: str, source: str) -> Path:
    """A card for the example agent with its module replaced by ``source``, under its own
    module name (the example's `my_agent` may already be imported by another test)."""
    (tmp_path / f"{module}.py").write_text(source)
    card = (EXAMPLE / "my_agent.toml").read_text().replace("my_agent:MyAgent", f"{module}:MyAgent")
    (tmp_path / "card.toml").write_text(card)
    return tmp_path / "card.toml"


def test_the_example_agent_passes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["agents", "check", str(EXAMPLE / "my_agent.toml"), "--steps", "5"]) == 0
    out = capsys.readouterr().out
    assert "14 checks, 0 failed" in out and "FAIL" not in out
    assert "same seed at 2 threads: 8 repeats of one update: identical" in out
    assert "same seed: weights and actions after 5 updates: identical" in out
    assert "resume: 2 + 3 updates give the 5-update run: identical" in out


def test_layers_built_outside_seeded_are_caught(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The example with its network built outside `with seeded(seed):`.
    src = (EXAMPLE / "my_agent.py").read_text()
    unseeded = src.replace("with seeded(seed):", "if True:")
    assert unseeded != src
    card = example_variant(tmp_path, "my_unseeded", unseeded)
    assert main(["agents", "check", str(card), "--steps", "5"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  same seed: initial weights: two agents built with seed 0 differ" in out
    assert "build every layer inside `with seeded(seed):`" in out
    assert "FAIL  same seed: weights and actions after 5 updates" in out
    assert "threads" not in out  # not blamed on threads: the cause is named above


def test_bad_card_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["agents", "check", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pldt-bench: error:") and len(err.splitlines()) == 1
    assert main(["agents", "check", str(EXAMPLE / "my_agent.toml"), "--task", "pong-mixed"]) == 2
    assert "pong-mixed" in capsys.readouterr().err


def test_a_generator_missing_from_generators_is_caught(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The example drawing observation noise from a generator it keeps but does not declare in
    # generators(): same seed, same run, but a resumed run draws other noise.
    src = (EXAMPLE / "my_agent.py").read_text()
    noisy = src.replace(
        "        self.opt = torch.optim.Adam(self.net.parameters(), lr=config.lr)\n",
        "        self.opt = torch.optim.Adam(self.net.parameters(), lr=config.lr)\n"
        "        self.noise = torch.Generator().manual_seed(seed)\n",
    ).replace(
        "loss = ((self.net(b.observations) - b.actions) ** 2).mean()",
        "x = b.observations + 0.1 * torch.randn(b.observations.shape, generator=self.noise)\n"
        "        loss = ((self.net(x) - b.actions) ** 2).mean()",
    )
    assert noisy.count("self.noise") == 2
    card = example_variant(tmp_path, "my_noisy", noisy)
    assert main(["agents", "check", str(card), "--steps", "6"]) == 1
    out = capsys.readouterr().out
    assert "same seed: weights and actions after 6 updates: identical" in out
    assert "FAIL  resume: 3 + 3 updates give the 6-update run: the resumed run differs" in out
    assert "generators()" in out


def test_an_update_that_depends_on_thread_order_is_caught(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The example made to differ between repeats only at more than one thread, as a backward
    # whose additions run in a thread-dependent order does (x[index] with repeated indices);
    # a module-level counter stands in for the race, so the test fails or passes every time.
    src = (EXAMPLE / "my_agent.py").read_text()
    racy = src.replace(
        "        loss = ((self.net(b.observations) - b.actions) ** 2).mean()\n",
        "        loss = ((self.net(b.observations) - b.actions) ** 2).mean()\n"
        "        if torch.get_num_threads() > 1:\n"
        "            _RACE.append(1)\n"
        "            loss = loss * (1.0 + 1e-3 * len(_RACE))\n",
    )
    racy = racy.replace("\n\n@dataclass", "\n_RACE: list[int] = []\n\n\n@dataclass", 1)
    assert racy.count("_RACE") == 3
    card = example_variant(tmp_path, "my_racy", racy)
    assert main(["agents", "check", str(card), "--steps", "4"]) == 1
    out = capsys.readouterr().out
    assert "ok    same seed: weights and actions after 4 updates: identical" in out  # 1 thread
    assert "FAIL  same seed at 2 threads: 8 repeats of one update: " in out
    assert "thread-dependent order" in out and "index_select" in out
