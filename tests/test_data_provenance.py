"""One provenance module (issue 15): the version and revision fields that datasets, policies
and runs record keep their format, and the data layer's floors hold — the dataset cache opens
without torch, and generation never imports the cache."""

from __future__ import annotations

import importlib.metadata
import json
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

import pldt_bench
from pldt_bench import provenance
from pldt_bench.data import generate, policy, policy_meta

ROOT = Path(__file__).resolve().parents[1]


def test_versions_keep_the_fields_datasets_and_runs_record() -> None:
    """The dataset cache's and run.json's list: pldt_bench first, then the installed packages
    in their fixed order (what data/cache.py recorded before this module existed)."""
    want = {"pldt_bench": pldt_bench.__version__}
    for name in ("numpy", "gymnasium", "gymnasium_robotics", "mujoco", "minari", "h5py",
                 "ale_py", "torch", "stable_baselines3"):  # fmt: skip
        try:
            want[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    got = provenance.versions()
    assert list(got.items()) == list(want.items())


def test_training_versions_are_what_shipped_policies_recorded() -> None:
    got = provenance.training_versions()
    assert list(got)[:3] == ["python", "torch", "numpy"]
    assert got["python"] == platform.python_version() and got["torch"] == torch.__version__
    assert got["numpy"] == np.__version__
    shipped = json.loads((policy_meta.policies_dir() / "hopper-medium.json").read_text())
    assert list(shipped["provenance"]["versions"]) == list(got)  # same keys, same order
    assert generate.versions() == {"pldt_bench": pldt_bench.__version__, **got}
    assert next(iter(generate.versions())) == "pldt_bench"


def test_git_revision_is_the_checkouts_head() -> None:
    rev = provenance.git_revision()
    if not (ROOT / ".git").exists():
        assert rev is None
        return
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()  # fmt: skip
    assert rev is not None and rev.removesuffix("-dirty") == head
    assert provenance.git_revision(ROOT / "no-such-checkout") is None


def test_machine_description() -> None:
    assert provenance.cpu_model()
    assert provenance.cpu_count() is None or provenance.cpu_count() >= 1
    load = provenance.loadavg()
    assert load is None or load >= 0.0


def test_the_cache_opens_without_torch_and_generation_without_the_cache() -> None:
    """`pldt-bench datasets list` must not pay torch's import (seconds); generation sits below
    the cache, which hands the mixture recipe its loader."""
    code = (
        "import sys\n"
        "import pldt_bench.data.generate\n"
        "assert 'pldt_bench.data.cache' not in sys.modules, 'generate imports the cache'\n"
        "import pldt_bench.data.cache, pldt_bench.data.measured, pldt_bench.data.policy_meta\n"
        "assert 'torch' not in sys.modules, 'the cache imports torch'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_policy_reexports_its_metadata_side() -> None:
    for name in ("PolicySpec", "Provenance", "Evaluation", "list_policies", "policies_dir",
                 "read_metadata", "resolve_policy", "FORMAT_VERSION", "KINDS"):  # fmt: skip
        assert getattr(policy, name) is getattr(policy_meta, name)
    assert tuple(policy.ACTIVATIONS) == policy_meta.ACTIVATION_NAMES
