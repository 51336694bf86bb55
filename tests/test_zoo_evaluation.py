"""The zoo measures through the one evaluator and scores through `scoring`, with the numbers of
its own former evaluator; its environments are the task factory's; its README text is package
data."""

from __future__ import annotations

import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import tomllib
import torch

from pldt_bench.catalog import registry
from pldt_bench.data.policy import BehaviourPolicy, PolicySpec
from pldt_bench.evaluation import run_episodes
from pldt_bench.evaluation.adapters import SeededPolicy
from pldt_bench.paths import catalog_dir
from pldt_bench.zoo.envs import ZooEnv, env_factory, zoo_env
from pldt_bench.zoo.evaluation import evaluate
from pldt_bench.zoo.ship import README_TEMPLATE, readme_template, write_readme

ROOT = Path(__file__).resolve().parents[1]
CARTPOLE = ZooEnv("cartpole", "test", "CartPole-v1", {}, 200, None, None, "none")


def _policy(kind: str, obs_dim: int, n_actions: int, seed: int) -> BehaviourPolicy:
    """A small policy with weights drawn from numpy (the same on every torch version)."""
    continuous = kind != "q_mlp"
    spec = PolicySpec(
        kind=kind, obs_shape=(obs_dim,), n_actions=n_actions, hidden=(8,),
        action_low=(-1.0,) * n_actions if continuous else (),
        action_high=(1.0,) * n_actions if continuous else (),
    )  # fmt: skip
    policy = BehaviourPolicy(spec)
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for t in policy.parameters():
            t.copy_(torch.as_tensor(rng.normal(0.0, 0.15, t.shape), dtype=t.dtype))
    return policy


# Measured by the zoo's own evaluator before it went through the one evaluator
# (pldt_bench/zoo/train.py:evaluate at commit 3829046; /tmp script, same policies and seeds):
# (return_mean, return_std, length_mean, normalised_score).
OLD_HOPPER_DETERMINISTIC = (178.15793869881674, 49.2204606679954, 91.4, 6.096968360296323)
OLD_HOPPER_SAMPLED = (10.879605437915256, 6.101656250570841, 15.0, 0.9571737088174863)
OLD_CARTPOLE_EPSILON = (12.333333333333334, 1.4907119849998598, 12.333333333333334, None)


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("hopper-deterministic", OLD_HOPPER_DETERMINISTIC),
        ("hopper-sampled", OLD_HOPPER_SAMPLED),
        ("cartpole-epsilon", OLD_CARTPOLE_EPSILON),
    ],
)
def test_the_zoo_evaluation_keeps_the_numbers_of_its_former_evaluator(case, expected):
    """Episodes of different lengths, with the actor's random numbers (SAC sampling, ε-greedy)
    drawn for the running episodes only: the returns are the former evaluator's to the bit;
    the normalised score is scoring's (it divides first, so it may differ in the last bit)."""
    if case.startswith("hopper"):
        policy, zenv = _policy("squashed_gaussian", 11, 3, 0), zoo_env("hopper")
        ev = evaluate(policy, zenv, episodes=5, first_seed=7, deterministic=case.endswith("c"))
    else:
        ev = evaluate(_policy("q_mlp", 4, 2, 1), CARTPOLE, episodes=6, first_seed=3, epsilon=0.3)
    mean, std, length, score = expected
    assert (ev.return_mean, ev.return_std, ev.length_mean) == (mean, std, length)
    if score is None:
        assert ev.normalised_score is None and ev.reference == ""
    else:
        assert ev.normalised_score == pytest.approx(score, rel=1e-15)
        assert ev.reference.startswith("hopper: D4RL")


def test_the_adapter_plays_a_behaviour_policy_in_the_one_evaluator():
    """SeededPolicy is the evaluator's Policy; tracked, it draws random numbers for running
    episodes only (the zoo's semantics), untracked for every row (the evaluator's) — the same
    numbers for a deterministic actor, different ones for a sampling actor once an episode
    has ended before the others."""
    policy = _policy("squashed_gaussian", 11, 3, 0)
    make = env_factory(zoo_env("hopper"))

    def play(deterministic: bool, tracked: bool) -> tuple[np.ndarray, np.ndarray]:
        actor = SeededPolicy(policy, np.random.default_rng(7), deterministic=deterministic)
        returns, lengths, _ = run_episodes(
            actor, actor.track(make) if tracked else make, 5, 7, None
        )
        return returns, lengths

    tracked, untracked = play(True, True), play(True, False)
    np.testing.assert_array_equal(tracked[0], untracked[0])
    assert len(set(tracked[1].tolist())) > 1  # episodes of different lengths
    assert tracked[0].mean() == OLD_HOPPER_DETERMINISTIC[0]
    sampled, sampled_all_rows = play(False, True), play(False, False)
    assert sampled[0].mean() == OLD_HOPPER_SAMPLED[0]
    assert not np.array_equal(sampled[0], sampled_all_rows[0])


def _old_atari_stack(spec, train: bool) -> gym.Env:
    """The zoo's Atari environment as it was built before it used make_task_env
    (pldt_bench/zoo/train.py:make_env at commit 3829046)."""
    import ale_py

    gym.register_envs(ale_py)
    env = gym.make(spec.env_id, **spec.env_kwargs)
    env = gym.wrappers.AtariPreprocessing(
        env, noop_max=30, frame_skip=4, screen_size=84, terminal_on_life_loss=train,
        grayscale_obs=True, scale_obs=False,
    )  # fmt: skip
    env = gym.wrappers.TimeLimit(env, spec.max_episode_steps)
    if train:
        env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(float(r))))
    return gym.wrappers.FrameStackObservation(env, 4)


@pytest.mark.parametrize("train", [False, True])
def test_atari_zoo_environments_are_the_task_env_plus_training_signals(train):
    """Training (life loss terminal inside the frame skip, rewards clipped) and evaluation
    environments step exactly as the zoo's own Atari stack did, through resets."""
    spec = next(t for t in registry() if t.env_name == "breakout" and t.variant is None)
    old, new = _old_atari_stack(spec, train), env_factory(zoo_env("breakout"), train=train)()
    assert old.observation_space == new.observation_space
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(old.reset(seed=5)[0], new.reset(seed=5)[0])
    ends = 0
    for t in range(600):
        action = int(rng.integers(4))
        a, b = old.step(action), new.step(action)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:4] == b[1:4], t
        if a[2] or a[3]:
            ends += 1
            np.testing.assert_array_equal(old.reset(seed=t)[0], new.reset(seed=t)[0])
    assert ends >= 1  # the episode ends (a life lost when training) were compared too
    old.close()
    new.close()


def test_the_readme_template_is_package_data_and_writes_the_committed_readme(tmp_path):
    """The README's fixed text is a file of the package (found through importlib.resources,
    listed as package data for a non-editable install), and write_readme still writes the
    committed datasets/policies/README.md byte for byte."""
    text = readme_template()
    assert text.startswith("# Shipped behaviour policies\n") and text.endswith("limit.\n")
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert README_TEMPLATE in package_data["package-data"]["pldt_bench.zoo"]
    shipped = catalog_dir("datasets") / "policies"
    copy = tmp_path / "policies"
    shutil.copytree(shipped, copy)
    assert write_readme(copy).read_text() == (shipped / "README.md").read_text()


# config.json of the parked run datasets/zoo-runs/hopper-td3-s0 as the zoo wrote it (commit
# 3829046), with a key ("eval_max_steps") that a later version renamed.
OLD_CONFIG = {
    "env": "hopper", "algorithm": "TD3", "total_steps": 1000000, "seed": 0, "quality": "expert",
    "eval_every": 10000, "eval_episodes": 10, "eval_seed": 1000000, "eval_epsilon": None,
    "eval_max_steps": None, "checkpoint_every_s": 300.0, "record_replay": True,
    "medium_score": 33.333333333333336, "hyperparameters": {}, "run": "", "init_from": "",
    "config_version": 1,
    "zoo_env": {
        "name": "hopper", "family": "mujoco", "env_id": "Hopper-v5", "env_kwargs": {},
        "max_episode_steps": 1000, "ref_min": -20.272305, "ref_max": 3234.3,
        "ref_source": "D4RL d4rl/infos.py (Farama-Foundation/D4RL); v1/v2 datasets reuse the "
        "v0 constants",
    },
}  # fmt: skip


def test_a_run_config_written_by_the_former_zoo_still_loads_and_resumes():
    """An old config.json gives the same JobConfig and ZooEnv, the task environment of the
    catalogue, and the settings a resume compares are the same (so --resume is accepted)."""
    from dataclasses import asdict

    from pldt_bench.zoo.config import MUTABLE, job_config, jsonable_config
    from pldt_bench.zoo.envs import task_spec

    cfg, zenv = job_config(OLD_CONFIG), ZooEnv(**OLD_CONFIG["zoo_env"])
    assert zenv == zoo_env("hopper")
    spec = task_spec(zenv)
    assert (spec.env_id, spec.max_episode_steps, spec.wrappers) == ("Hopper-v5", 1000, ())
    mine = {**jsonable_config(cfg), "zoo_env": asdict(zenv)}
    assert [
        k for k in mine if k not in MUTABLE and k in OLD_CONFIG and OLD_CONFIG[k] != mine[k]
    ] == []


def test_building_the_policies_commands_loads_neither_torch_nor_sb3():
    import subprocess
    import sys

    code = (
        "import sys, argparse, pldt_bench.cli.zoo as c;"
        "c.register(argparse.ArgumentParser().add_subparsers());"
        "print('torch' in sys.modules, 'stable_baselines3' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.stdout.split() == ["False", "False"], out.stderr
