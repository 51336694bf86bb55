"""Where a result came from: package versions, the git revision, the machine.

One module for what every artefact records about how it was made — a dataset's metadata
(``data/cache.py``), a generated dataset's recipe record (``data/generate.py``), a behaviour
policy's JSON (``zoo``), a run's ``run.json`` (``runner``) and a build's ``build.json``. It sits on
the bottom floor (it imports nothing of pldt_bench but the package's version), so any floor can
use it.

Two version lists exist because two kinds of files already record them, and files written
before this module must keep reading the same (their fields are unchanged):

- :func:`versions`: ``pldt_bench`` and the packages that decide a dataset's or a run's numbers
  (:data:`RECORDED_PACKAGES`), read from the installed metadata — dataset provenance and
  ``run.json``;
- :func:`training_versions`: ``python``, ``torch``, ``numpy`` and the packages that shape a
  trained policy (:data:`TRAINING_PACKAGES`) — a behaviour policy's provenance; and
  :func:`generator_versions` = ``pldt_bench`` + those, a generated dataset's recipe record.

A package that is not installed is recorded by omission. Versions are read from the installed
metadata, never by importing the package: importing gymnasium_robotics prints its Adroit notice,
and importing ale_py or stable_baselines3 costs seconds.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from pldt_bench.version import __version__

RECORDED_PACKAGES = (
    "numpy", "gymnasium", "gymnasium_robotics", "mujoco", "minari", "h5py", "ale_py", "torch",
    "stable_baselines3",
)  # fmt: skip
"""The packages :func:`versions` records (dataset provenance, ``run.json``), in this order."""

TRAINING_PACKAGES = ("stable_baselines3", "gymnasium", "mujoco", "gymnasium_robotics", "ale_py")
"""The packages :func:`training_versions` records after python, torch and numpy."""

_REPO = Path(__file__).resolve().parents[1]  # the checkout holding pldt_bench/, if any


def installed_versions(names: Iterable[str]) -> dict[str, str]:
    """``{name: version}`` of the installed distributions among `names`, in their order."""
    out: dict[str, str] = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:  # optional: absence recorded by omission
            continue
    return out


def versions() -> dict[str, str]:
    """``pldt_bench`` and :data:`RECORDED_PACKAGES`: what a dataset's provenance and a run's
    ``run.json`` record."""
    return {"pldt_bench": __version__, **installed_versions(RECORDED_PACKAGES)}


def training_versions() -> dict[str, str]:
    """Versions of the packages that shape a trained policy (a behaviour policy's provenance)."""
    # torch's own version string, as policies have always recorded it; imported here only (the
    # data layer's cache must open without paying torch's import), and every caller that
    # trains or runs a network has imported it already.
    import torch

    out = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__}
    return {**out, **installed_versions(TRAINING_PACKAGES)}


def generator_versions() -> dict[str, str]:
    """``pldt_bench`` and :func:`training_versions`: what a generated dataset's recipe record
    holds (its ``versions``, which a dataset's provenance lays over :func:`versions`)."""
    return {"pldt_bench": __version__, **training_versions()}


def git_revision(repo: Path | None = None) -> str | None:
    """HEAD of the checkout the package runs from, "-dirty" if modified (None when installed)."""
    repo = _REPO if repo is None else repo
    if not (repo / ".git").exists():
        return None
    try:
        rev = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
            timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("-dirty" if dirty else "")


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo, else platform), e.g. 'AMD EPYC'."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover - no /proc
        pass
    return platform.processor() or platform.machine()


def cpu_count() -> int | None:
    """Logical CPUs of the machine (``os.cpu_count()``; None when unknown)."""
    return os.cpu_count()


def loadavg() -> float | None:
    """The one-minute load average, to two decimals: did the run share its CPUs?"""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover - platforms without getloadavg
        return None


__all__ = [
    "RECORDED_PACKAGES",
    "TRAINING_PACKAGES",
    "cpu_count",
    "cpu_model",
    "generator_versions",
    "git_revision",
    "installed_versions",
    "loadavg",
    "training_versions",
    "versions",
]
