"""A non-editable install carries the catalogues as package data and works from anywhere."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_ships_catalogues_and_registry_loads_outside_the_checkout(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(wheels), str(ROOT)],
        check=True, cwd=tmp_path,
    )  # fmt: skip
    (wheel,) = wheels.glob("pldt_bench-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for family in ("mujoco", "cheetah_dir", "maze2d", "adroit", "atari"):
        assert f"pldt_bench/_catalog/envs/{family}.toml" in names
    assert "pldt_bench/_catalog/datasets/policies/hopper-medium.safetensors" in names
    assert "pldt_bench/_catalog/datasets/replay/hopper-medium-replay-v0.npz" in names
    assert not [n for n in names if "zoo-runs" in n]  # parked training runs stay in the repo

    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True, cwd=tmp_path,
    )  # fmt: skip
    code = (
        "import pldt_bench, pldt_bench.paths as p, gymnasium as gym;"
        f"assert str(p.catalog_dir('envs')).startswith({str(target)!r}), p.catalog_dir('envs');"
        "print(len(pldt_bench.registry()), gym.spec('pldt_bench/hopper-medium').id)"
    )
    env = {k: v for k, v in os.environ.items() if k != "PLDT_BENCH_CATALOG"}
    env["PYTHONPATH"] = str(target)
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["72", "pldt_bench/hopper-medium"]


def test_version_is_the_one_pyproject_states() -> None:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    from pldt_bench.version import __version__

    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert __version__ == project["version"]
