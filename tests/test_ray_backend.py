"""The Ray backend (optional extra): a local Ray instance runs a tiny suite to results
identical in content (returns, lengths, scores per run and step) to the local backend's."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import hopper_episodes

from pldt_bench.results import ResultsStore, content
from pldt_bench.runner import load_suite, run_suite

ray = pytest.importorskip(
    "ray", reason="the Ray backend is an optional extra: pip install -e .[ray]"
)

SUITE = """
name = "tiny-ray"
tasks = ["hopper-medium"]
seeds = [0, 1]

[budget]
steps = 20
eval_every = 10
eval_episodes = 2
eval_max_episode_steps = 30
checkpoint_every = 10
log_every = 5

[task.hopper-medium]
dataset_file = "tiny.npz"

[[agent]]
card = "dt"
set = { n_layer = 1, n_embd = 32, context = 5, batch_size = 8, warmup_steps = 4 }

[[agent]]
card = "bc"
set = { hidden_dim = 32, batch_size = 16 }
"""


def tiny_dataset(path: Path) -> None:
    hopper_episodes(n=6, steps=40).save_npz(path)


@pytest.mark.slow
def test_ray_gives_the_local_backends_results(tmp_path: Path) -> None:
    tiny_dataset(tmp_path / "tiny.npz")
    (tmp_path / "tiny-ray.toml").write_text(SUITE)
    suite = load_suite(tmp_path / "tiny-ray.toml")
    on_ray = run_suite(suite, backend="ray", workers=2, results_root=tmp_path / "ray",
                       runs_root=tmp_path / "ray-runs", progress=False)  # fmt: skip
    assert not on_ray.failed and len(on_ray.done) == 4 and on_ray.evals_after == 8
    local = run_suite(suite, results_root=tmp_path / "local", runs_root=tmp_path / "local-runs",
                      progress=False)  # fmt: skip
    assert not local.failed and local.evals_after == 8
    a = list(ResultsStore(tmp_path / "ray").iter_evals("tiny-ray"))
    b = list(ResultsStore(tmp_path / "local").iter_evals("tiny-ray"))
    assert len(a) == len(b) == 8 and content(a) == content(b)
    assert not ray.is_initialized()  # the backend shut down the instance it started
