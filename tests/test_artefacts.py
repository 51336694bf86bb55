"""The committed artefact budget (issue 15): the tracked binary files of the working tree stay
under the number `datasets/README.md` states, so that the repository does not grow by parked
training runs and re-committed weights that never delta-compress."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BINARY_SUFFIXES = (".safetensors", ".npz", ".png", ".hdf5", ".h5", ".pt", ".gz")


def stated_budget_mb() -> float:
    text = (ROOT / "datasets" / "README.md").read_text(encoding="utf-8")
    m = re.search(r"\*\*Committed artefact budget: (\d+(?:\.\d+)?) MB\*\*", text)
    assert m, "datasets/README.md must state '**Committed artefact budget: N MB**'"
    return float(m.group(1))


def is_binary(path: Path) -> bool:
    if path.name.endswith(BINARY_SUFFIXES):
        return True
    with path.open("rb") as f:
        return b"\0" in f.read(8192)


def tracked_binaries(root: Path) -> dict[str, int]:
    out = subprocess.run(
        ["git", "-C", str(root), "ls-files", "-z"], capture_output=True, check=True
    ).stdout
    sizes = {}
    for name in out.decode("utf-8", "surrogateescape").split("\0"):
        path = root / name
        if name and path.is_file() and is_binary(path):
            sizes[name] = path.stat().st_size
    return sizes


def over_budget(sizes: dict[str, int], budget_mb: float) -> str | None:
    """None when within budget, else a one-line message naming the largest files."""
    total = sum(sizes.values())
    if total <= budget_mb * 1e6:
        return None
    largest = sorted(sizes.items(), key=lambda kv: -kv[1])[:5]
    names = ", ".join(f"{n} ({s / 1e6:.1f} MB)" for n, s in largest)
    return (
        f"tracked binary files total {total / 1e6:.1f} MB, over the {budget_mb:g} MB budget of "
        f"datasets/README.md; largest: {names}. Remove finished parked runs "
        "(datasets/zoo-runs/README.md) or raise the budget with a reason"
    )


@pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout"
)
def test_tracked_binaries_fit_the_stated_budget() -> None:
    sizes = tracked_binaries(ROOT)
    assert sizes, "no binary files found: the scan is broken (policies are tracked)"
    assert any(n.startswith("datasets/policies/") for n in sizes)
    message = over_budget(sizes, stated_budget_mb())
    assert message is None, message


def test_the_check_fails_over_budget() -> None:
    sizes = {"datasets/zoo-runs/x/checkpoint.safetensors": 60_000_000, "a.png": 50_000_000}
    msg = over_budget(sizes, 100)
    assert msg is not None and "110.0 MB, over the 100 MB" in msg
    assert msg.index("zoo-runs") < msg.index("a.png")  # largest first
    assert over_budget(sizes, 110) is None


def test_binary_detection(tmp_path: Path) -> None:
    (tmp_path / "w.json").write_text('{"a": 1}')
    (tmp_path / "blob").write_bytes(b"abc\0def")
    (tmp_path / "x.npz").write_bytes(b"PK")
    assert not is_binary(tmp_path / "w.json")
    assert is_binary(tmp_path / "blob") and is_binary(tmp_path / "x.npz")
