"""Dataset recipes: dispatch, provenance, determinism, and Atari frame storage."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
import pytest
import torch

from pldt_bench.catalog import get_task
from pldt_bench.data import collect as collect_mod
from pldt_bench.data import generate as generate_mod
from pldt_bench.data.collect import collect, task_env_fns
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.generate import DQN_EPSILON, generate
from pldt_bench.data.policy import BehaviourPolicy, PolicySpec
from pldt_bench.data.samplers import SegmentSampler
from pldt_bench.errors import DataError, UnknownIdError

try:
    from pldt_bench.catalog.datasets import DatasetSpec
except ImportError:  # the dataset-card module is being written; same fields

    @dataclasses.dataclass(frozen=True)
    class DatasetSpec:  # type: ignore[no-redef]
        id: str
        task: str
        source: str
        recipe: str
        policies: tuple[str, ...]
        components: tuple[str, ...]
        n_steps: int
        seed: int
        params: Mapping[str, Any]
        minari_id: str | None
        d4rl_file: str | None
        checksum: str | None
        description: str
        differences: str


def card(recipe: str, task: str = "hopper-random", **kw: Any) -> DatasetSpec:
    fields = dict(
        id=f"{task}-test-v0", task=task, source="generated", recipe=recipe, policies=(),
        components=(), n_steps=200, seed=0, params=MappingProxyType({}), minari_id=None,
        d4rl_file=None, checksum=None, description="test card", differences="",
    )  # fmt: skip
    fields.update(kw)
    if isinstance(fields["params"], dict):
        fields["params"] = MappingProxyType(fields["params"])
    return DatasetSpec(**fields)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def saved_policy(tmp_path, spec: PolicySpec, seed: int = 0, name: str = "pol") -> str:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = BehaviourPolicy(spec, name=name)
    return str(policy.save(tmp_path / name))


def sha256(path) -> str:
    with open(path, "rb") as f:
        return "sha256:" + hashlib.sha256(f.read()).hexdigest()


SAC_HOPPER = PolicySpec("squashed_gaussian", (11,), 3, action_low=(-1.0,) * 3,
                        action_high=(1.0,) * 3)  # fmt: skip


# ---------------------------------------------------------------------------- recipes
def test_random_recipe_provenance_and_determinism() -> None:
    task = get_task("hopper-random")
    ds = generate(card("random", n_steps=300, seed=7, params={"n_envs": 2}), task, progress=False)
    assert ds.n_steps == 300
    m = ds.metadata
    assert m["recipe"] == "random" and m["seed"] == 7 and m["n_envs"] == 2
    assert m["task"] == "hopper-random" and m["env_id"] == "Hopper-v5"
    assert m["policies"] == [] and m["params"] == {"n_envs": 2}
    assert {"numpy", "gymnasium", "mujoco", "torch", "pldt_bench"} <= set(m["versions"])
    again = generate(card("random", n_steps=300, seed=7, params={"n_envs": 2}), task)
    other = generate(card("random", n_steps=300, seed=8, params={"n_envs": 2}), task)
    assert ds.checksum() == again.checksum() != other.checksum()
    # Actions are uniform over Hopper's [-1, 1]^3 box.
    np.testing.assert_allclose(ds.actions.mean(axis=0), 0.0, atol=0.1)
    assert ds.actions.min() >= -1.0 and ds.actions.max() <= 1.0


def test_delayed_task_data_is_generated_on_the_dense_env() -> None:
    spec = card("random", n_steps=150, seed=1, params={"n_envs": 2})
    dense = generate(spec, get_task("hopper-medium"), progress=False)
    delayed = generate(spec, get_task("hopper-medium-delayed"), progress=False)
    assert dense.checksum() == delayed.checksum()
    assert delayed.metadata["task"] == "hopper-medium-delayed"
    assert (delayed.rewards != 0).mean() > 0.9  # per-step rewards, not moved to the end


def test_policy_recipe_samples_like_d4rl_and_records_the_policy(tmp_path) -> None:
    path = saved_policy(tmp_path, SAC_HOPPER, seed=3)
    task = get_task("hopper-medium")
    sampled = generate(card("policy", policies=(path,), n_steps=250, seed=2,
                            params={"n_envs": 2}), task)  # fmt: skip
    greedy = generate(card("policy", policies=(path,), n_steps=250, seed=2,
                           params={"n_envs": 2, "deterministic": True}), task)  # fmt: skip
    assert sampled.checksum() != greedy.checksum()
    [record] = sampled.metadata["policies"]
    assert record["name"] == path and record["json_sha256"] == sha256(path)
    assert record["weights_sha256"] == sha256(path.replace(".json", ".safetensors"))
    assert sampled.metadata["acting"]["deterministic"] is False
    # generate adds provenance only: the data is what collect gives for the same policy/seed.
    from pldt_bench.data.policy import load_policy

    policy = load_policy(path)
    direct = collect(task_env_fns(task, 2),
                     lambda o, rng: policy.act(o, rng, deterministic=False), 250, 2)  # fmt: skip
    assert direct.checksum() == sampled.checksum()
    with pytest.raises(DataError, match="exactly one policy"):
        generate(card("policy", policies=(path, path)), task)


def test_replay_recipe_takes_the_file_as_is(tmp_path, monkeypatch) -> None:
    recorded = collect([lambda: __import__("gymnasium").make("Hopper-v5")] * 2, None, 120, 0)
    recorded = dataclasses.replace(recorded, metadata=MappingProxyType({"run": "zoo/hopper"}))
    recorded.save_npz(tmp_path / "replay" / "hopper.npz")
    monkeypatch.setattr(generate_mod, "catalog_dir", lambda name: tmp_path)
    task = get_task("hopper-medium-replay")
    ds = generate(card("replay", params={"file": "replay/hopper.npz"}, n_steps=120), task)
    assert ds.checksum() == recorded.checksum()
    assert ds.metadata["source_metadata"] == {"run": "zoo/hopper"}
    assert ds.metadata["file_sha256"] == sha256(tmp_path / "replay" / "hopper.npz")
    # n_steps is an upper bound for a replay buffer; the default file is replay/<id>.npz.
    recorded.save_npz(tmp_path / "replay" / "hopper-medium-replay-test-v0.npz")
    spec = card("replay", task="hopper-medium-replay", n_steps=1000, params={"n_envs": 8})
    assert generate(spec, task).checksum() == recorded.checksum()
    with pytest.raises(DataError, match="raise n_steps"):
        generate(card("replay", params={"file": "replay/hopper.npz"}, n_steps=99), task)
    with pytest.raises(DataError, match="missing"):
        generate(card("replay", params={"file": "replay/nope.npz"}), task)


def test_mixture_concatenates_components_in_order(monkeypatch) -> None:
    parts = {
        "a-v0": collect([lambda: __import__("gymnasium").make("Hopper-v5")], None, 50, 0),
        "b-v0": collect([lambda: __import__("gymnasium").make("Hopper-v5")], None, 70, 1),
    }
    spec = card("mixture", components=("b-v0", "a-v0"), n_steps=120)
    with pytest.raises(DataError, match="through a loader"):
        generate(spec, get_task("hopper-medium-expert"))  # generation never imports the cache
    ds = generate(spec, get_task("hopper-medium-expert"), load=parts.__getitem__)
    assert ds.checksum() == EpisodeSet.concatenate([parts["b-v0"], parts["a-v0"]]).checksum()
    assert [c["id"] for c in ds.metadata["components"]] == ["b-v0", "a-v0"]
    assert ds.metadata["components"][0]["checksum"] == parts["b-v0"].checksum()


def test_a_multi_direction_mixture_labels_every_step_with_its_direction() -> None:
    """cheetah-dir-expert: PLDT gives each training segment and each evaluated direction the
    prompt of its own direction, read off the 'direction' extra; without it PLDT had only a
    'default' prompt and failed at its first evaluation ("no prompt for task '1.0'")."""
    from conftest import hopper_episodes

    from pldt_bench.algos.pldt import _split_by_task

    def part(task: str, n: int, seed: int) -> EpisodeSet:
        ds = hopper_episodes(n=n, steps=20, seed=seed)
        return dataclasses.replace(ds, metadata=MappingProxyType({**ds.metadata, "task": task}))

    parts = {"f-v0": part("cheetah-dir-forward-expert", 3, 0),
             "b-v0": part("cheetah-dir-backward-expert", 2, 1)}  # fmt: skip
    n = parts["f-v0"].n_steps + parts["b-v0"].n_steps
    spec = card("mixture", task="cheetah-dir-expert", components=("f-v0", "b-v0"), n_steps=n)
    ds = generate(spec, get_task("cheetah-dir-expert"), load=parts.__getitem__)
    d = ds.extras["direction"]
    k = parts["f-v0"].n_steps
    assert d.shape == (n,) and (d[:k] == 1.0).all() and (d[k:] == -1.0).all()
    by_task = _split_by_task(ds)
    assert isinstance(by_task, dict) and sorted(by_task) == ["-1.0", "1.0"]
    assert by_task["1.0"].n_episodes == 3 and by_task["-1.0"].n_episodes == 2
    # A one-task mixture (medium-expert) gets no label; a component of no direction is refused.
    plain = generate(card("mixture", task="hopper-medium-expert", components=("f-v0",),
                          n_steps=k), get_task("hopper-medium-expert"), load=parts.__getitem__)  # fmt: skip
    assert "direction" not in plain.extras
    parts["h-v0"] = part("hopper-medium", 2, 2)
    bad = card("mixture", task="cheetah-dir-expert", components=("f-v0", "h-v0"),
               n_steps=k + parts["h-v0"].n_steps)  # fmt: skip
    with pytest.raises(DataError, match="must come from a task of one of its directions"):
        generate(bad, get_task("cheetah-dir-expert"), load=parts.__getitem__)


def test_waypoint_recipe() -> None:
    spec = card("waypoint", task="maze2d-umaze", n_steps=650, seed=4, params={"n_envs": 2})
    ds = generate(spec, get_task("maze2d-umaze"))
    assert ds.n_steps == 650 and "goals" in ds.extras
    assert sorted(ds.lengths.tolist()) == [25, 25, 300, 300]
    assert ds.metadata["noise_std"] == 0.5 and ds.metadata["recipe"] == "waypoint"


def test_bad_cards_are_refused() -> None:
    task = get_task("hopper-random")
    with pytest.raises(UnknownIdError, match="did you mean 'random'"):
        generate(card("randon"), task)
    with pytest.raises(DataError, match="unknown parameter 'noise'"):
        generate(card("random", params={"noise": 0.1}), task)
    with pytest.raises(DataError, match="uses no policy"):
        generate(card("random", policies=("x",)), task)
    with pytest.raises(DataError, match="n_envs"):
        generate(card("random", params={"n_envs": 0}), task)


# ---------------------------------------------------------------------------- Atari
def test_atari_single_frames_rebuild_the_envs_stacks() -> None:
    """atari_dt pads the first stack with the reset frame; the samplers repeat an episode's
    first frame. Both must give the same observations, at episode starts especially (a short
    time limit puts several starts in the data)."""
    fns = task_env_fns("pong-mixed", 2, max_episode_steps=20)
    full = collect(fns, None, 90, seed=3)
    single = collect(fns, None, 90, seed=3, store_obs=generate_mod._newest_frame, frame_stack=4)
    assert full.observations.shape == (90, 4, 84, 84) and single.observations.shape == (90, 84, 84)
    np.testing.assert_array_equal(single.offsets, full.offsets)
    assert single.n_episodes >= 4
    for i in range(single.n_episodes):  # the rule, spelled out
        a, b = single.offsets[i], single.offsets[i + 1]
        idx = a + np.maximum(np.arange(b - a)[:, None] + np.arange(-3, 1), 0)
        np.testing.assert_array_equal(single.observations[idx], full.observations[a:b])
        np.testing.assert_array_equal(single.final_observations[i], full.final_observations[i][-1])


def test_the_segment_sampler_rebuilds_the_envs_stacks() -> None:
    """The same check through the project's SegmentSampler (what agents actually see)."""
    fns = task_env_fns("pong-mixed", 2, max_episode_steps=20)
    full = collect(fns, None, 90, seed=3)
    single = collect(fns, None, 90, seed=3, store_obs=generate_mod._newest_frame, frame_stack=4)
    batch = SegmentSampler(single, 5, 1.0, np.random.default_rng(0)).sample(64)
    real = batch.mask
    np.testing.assert_array_equal(batch.observations[real], full.observations[batch.indices[real]])


@pytest.mark.slow
def test_dqn_mixture_equal_shares_epsilon_greedy_single_frames(tmp_path) -> None:
    spec_q = PolicySpec("q_cnn", (4, 84, 84), 6, hidden=(64,))
    stages = tuple(saved_policy(tmp_path, spec_q, seed=k, name=f"stage{k}") for k in range(2))
    spec = card("dqn_mixture", task="pong-mixed", policies=stages, n_steps=161, seed=5,
                params={"n_envs": 2})  # fmt: skip
    ds = generate(spec, get_task("pong-mixed"))
    assert ds.n_steps == 161 and ds.frame_stack == 4
    assert ds.observations.shape == (161, 84, 84) and ds.observations.dtype == np.uint8
    assert ds.actions.dtype == np.int64 and set(np.unique(ds.actions)) <= set(range(6))
    m = ds.metadata
    assert m["epsilon"] == DQN_EPSILON == 0.01 and m["frame_stack"] == 4
    assert [s["n_steps"] for s in m["stages"]] == [81, 80]
    assert [s["policy"] for s in m["stages"]] == list(stages)
    assert [p["name"] for p in m["policies"]] == list(stages)
    assert m["stages"][0]["seed"] != m["stages"][1]["seed"]


def test_zero_padded_frame_stacks_are_refused(monkeypatch) -> None:
    import gymnasium as gym
    from gymnasium.wrappers import FrameStackObservation

    class Frames(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (8, 8), np.uint8)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.full((8, 8), 7, np.uint8), {}

        def step(self, action):
            return np.full((8, 8), 9, np.uint8), 0.0, False, False, {}

    monkeypatch.setattr(
        collect_mod, "make_env",
        lambda task, **kw: FrameStackObservation(Frames(), 4, padding_type="zero"),
    )  # fmt: skip
    with pytest.raises(DataError, match="reset frame repeated"):
        generate_mod._check_frame_stack(get_task("pong-mixed"), {})
