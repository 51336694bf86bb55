"""The environment pack: registration, check_env on every task, wrappers, Cheetah-dir, Atari."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import warnings
from types import MappingProxyType

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import TimeLimit

import pldt_bench
from pldt_bench.catalog import WRAPPER_NAMES, WrapperSpec, get_task, registry
from pldt_bench.environments import (
    CHEETAH_DIR_ID,
    WRAPPERS,
    AtariDT,
    DelayedReward,
    FlattenGoal,
    IntervalReward,
    make_task_env,
    register_all,
)
from pldt_bench.environments.cheetah_dir import CheetahDirEnv
from pldt_bench.errors import BenchError, CatalogError, UnknownIdError

TASK_IDS = [spec.id for spec in registry()]
GYM_IDS = [CHEETAH_DIR_ID, *(f"pldt_bench/{t}" for t in TASK_IDS)]

# Warnings check_env may give for a correct env: we check the wrapped env on purpose (the
# wrappers are what we ship), and MuJoCo/maze observations are unbounded by design.
_EXPECTED_WARNINGS = (
    "is different from the unwrapped version",
    "observation space minimum value is -infinity",
    "observation space maximum value is infinity",
)


def _rollout(env: gym.Env, seed: int, n_steps: int | None = None):
    """Reset with ``seed``, act with actions drawn from a seeded action space until the end."""
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    observations, rewards, infos, ends = [obs], [], [], []
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        ends.append((terminated, truncated))
        if terminated or truncated or (n_steps is not None and len(rewards) == n_steps):
            return observations, rewards, infos, ends


def _wrapper_chain(env: gym.Env) -> list[str]:
    """Class names from the outermost wrapper to the raw env."""
    names = []
    while True:
        names.append(type(env).__name__)
        if not isinstance(env, gym.Wrapper):
            return names
        env = env.env


# -- registration ---------------------------------------------------------------------------


def test_every_task_is_registered_once():
    ours = sorted(i for i in gym.registry if i.startswith("pldt_bench/"))
    assert len(TASK_IDS) == 72
    assert ours == sorted(GYM_IDS)
    assert len(ours) == 73


def test_register_all_twice_is_silent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_all()
        register_all()
    assert gym.spec("pldt_bench/hopper-medium").kwargs == {"task": "hopper-medium"}


def test_wrapper_names_match_catalogue():
    assert set(WRAPPERS) == set(WRAPPER_NAMES)
    for cls in WRAPPERS.values():
        assert issubclass(cls, gym.Wrapper)
        assert issubclass(cls, gym.utils.RecordConstructorArgs)


def test_import_stays_light():
    # ale-py, gymnasium-robotics, MuJoCo and torch load on the first make that needs them.
    code = (
        "import sys, pldt_bench, gymnasium as gym; "
        "assert 'pldt_bench/hopper-medium' in gym.registry; "
        "print(sorted(m for m in ('torch', 'ale_py', 'gymnasium_robotics', 'mujoco', 'cv2') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_unknown_ids_suggest_the_close_match():
    with pytest.raises(gym.error.NameNotFound, match="hopper-medium"):
        gym.make("pldt_bench/hoper-medium")
    with pytest.raises(UnknownIdError, match="did you mean 'hopper-medium'"):
        make_task_env("hoper-medium")


# -- every registered id passes gymnasium's checker and has the catalogue's time limit ------


@pytest.mark.parametrize("gym_id", GYM_IDS)
def test_check_env(gym_id: str):
    env = gym.make(gym_id)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        unexpected = [
            str(w.message)
            for w in caught
            if not any(text in str(w.message) for text in _EXPECTED_WARNINGS)
        ]
        assert unexpected == []
        task = gym_id.removeprefix("pldt_bench/")
        want = 200 if gym_id == CHEETAH_DIR_ID else get_task(task).max_episode_steps
        assert env.spec is not None and env.spec.max_episode_steps == want
    finally:
        env.close()


def test_cheetah_dir_unwrapped_passes_check_env():
    env = CheetahDirEnv(direction=-1.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True, skip_close_check=True)
    assert not [w for w in caught if "infinity" not in str(w.message)]
    env.close()


@pytest.mark.parametrize(
    ("task", "steps"),
    [
        ("halfcheetah-random", 1000),  # never terminates, so the limit ends it
        ("cheetah-dir-backward-expert-delayed", 200),
        ("maze2d-open", 150),  # registered PointMaze_Open-v3 limit is 300
        ("pen-human", 100),  # registered AdroitHandPen-v1 limit is 200
    ],
)
def test_time_limit_counts_agent_steps(task: str, steps: int):
    env = make_task_env(task)
    assert _wrapper_chain(env).count("TimeLimit") == 1  # the registered limit is switched off
    _, rewards, _, ends = _rollout(env, seed=0)
    assert len(rewards) == steps == get_task(task).max_episode_steps
    assert ends[-1] == (False, True)
    assert all(end == (False, False) for end in ends[:-1])
    env.close()


# -- reward wrappers ------------------------------------------------------------------------


def test_delayed_reward_on_a_terminated_hopper_episode():
    dense_env, delayed_env = make_task_env("hopper-medium"), make_task_env("hopper-medium-delayed")
    _, dense, _, dense_ends = _rollout(dense_env, seed=3)
    _, emitted, infos, ends = _rollout(delayed_env, seed=3)
    assert ends == dense_ends and ends[-1] == (True, False)  # random Hopper falls over
    assert 5 < len(emitted) < 1000
    assert [info["dense_reward"] for info in infos] == dense
    assert emitted[:-1] == [0.0] * (len(emitted) - 1)
    assert emitted[-1] == sum(dense) and sum(dense) != 0.0
    dense_env.close()
    delayed_env.close()


def test_delayed_reward_on_a_truncated_episode():
    env = make_task_env("halfcheetah-medium-delayed", max_episode_steps=7)
    assert _wrapper_chain(env)[:2] == ["DelayedReward", "TimeLimit"]
    _, emitted, infos, ends = _rollout(env, seed=0)
    assert len(emitted) == 7 and ends[-1] == (False, True)
    dense = [info["dense_reward"] for info in infos]
    assert emitted == [0.0] * 6 + [sum(dense)]
    # The next episode starts from zero again.
    _, emitted2, infos2, _ = _rollout(env, seed=1)
    assert emitted2[-1] == sum(info["dense_reward"] for info in infos2)
    env.close()


def test_interval_reward_releases_every_k_steps_and_at_the_end():
    env = IntervalReward(gym.make("HalfCheetah-v5", max_episode_steps=10), interval=3)
    _, emitted, infos, ends = _rollout(env, seed=0)
    dense = [info["dense_reward"] for info in infos]
    assert ends[-1] == (False, True) and len(emitted) == 10
    released_at = [t + 1 for t, r in enumerate(emitted) if r != 0.0]
    assert released_at == [3, 6, 9, 10]
    for stop, start in zip([3, 6, 9, 10], [0, 3, 6, 9], strict=True):
        assert emitted[stop - 1] == pytest.approx(sum(dense[start:stop]), abs=1e-12)
    assert sum(emitted) == pytest.approx(sum(dense), abs=1e-12)
    env.close()


def test_interval_one_is_the_dense_env():
    dense_env = gym.make("Hopper-v5", max_episode_steps=50)
    env = IntervalReward(gym.make("Hopper-v5", max_episode_steps=50), interval=1)
    obs_a, dense, _, ends_a = _rollout(dense_env, seed=5)
    obs_b, emitted, _, ends_b = _rollout(env, seed=5)
    assert emitted == dense and ends_a == ends_b
    np.testing.assert_array_equal(np.array(obs_a), np.array(obs_b))


def test_interval_reward_from_a_catalogue_spec_sits_outside_the_time_limit():
    spec = dataclasses.replace(
        get_task("hopper-medium"),
        wrappers=(WrapperSpec("interval_reward", MappingProxyType({"interval": 4})),),
    )
    env = make_task_env(spec, max_episode_steps=6)
    chain = _wrapper_chain(env)
    assert chain.index("IntervalReward") < chain.index("TimeLimit")
    _, emitted, infos, ends = _rollout(env, seed=0)
    if ends[-1] == (False, True):  # Hopper did not fall in 6 steps: releases at 4 and 6
        assert [t + 1 for t, r in enumerate(emitted) if r != 0.0] == [4, 6]
    assert sum(emitted) == pytest.approx(sum(i["dense_reward"] for i in infos), abs=1e-12)
    env.close()


@pytest.mark.parametrize("interval", [0, -2, 2.5, True, "3"])
def test_interval_must_be_a_positive_int(interval):
    with pytest.raises(BenchError, match="positive integer"):
        IntervalReward(gym.make("Hopper-v5"), interval=interval)


def test_reward_wrappers_must_come_last():
    spec = dataclasses.replace(
        get_task("maze2d-umaze"),
        wrappers=(WrapperSpec("delayed_reward"), WrapperSpec("flatten_goal")),
    )
    with pytest.raises(CatalogError, match="last"):
        make_task_env(spec)


def test_bad_max_episode_steps():
    with pytest.raises(BenchError, match="positive integer"):
        make_task_env("hopper-medium", max_episode_steps=0)


# -- FlattenGoal ----------------------------------------------------------------------------


def test_flatten_goal_layout():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    raw = gym.make("PointMaze_UMaze-v3", **get_task("maze2d-umaze").env_kwargs)
    env = make_task_env("maze2d-umaze")
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (6,), np.float64)
    raw_obs, _ = raw.reset(seed=4)
    obs, _ = env.reset(seed=4)
    for t in range(20):
        want = np.concatenate([raw_obs["observation"], raw_obs["desired_goal"]])
        assert obs.dtype == np.float64 and obs.shape == (6,)
        np.testing.assert_array_equal(obs, want)
        action = np.array([np.cos(t), np.sin(t)], dtype=np.float32)
        raw_obs = raw.step(action)[0]
        obs = env.step(action)[0]
    # achieved_goal is left out, and it is the position already in obs[0:2].
    np.testing.assert_array_equal(raw_obs["achieved_goal"], obs[:2])
    raw.close()
    env.close()


def test_flatten_goal_refuses_a_box_env():
    with pytest.raises(BenchError, match="desired_goal"):
        FlattenGoal(gym.make("Hopper-v5"))


# -- Atari ----------------------------------------------------------------------------------


def test_atari_observation_and_wrapper_order():
    env = make_task_env("breakout-mixed")
    chain = _wrapper_chain(env)
    # The agent-step limit sits outside the frame skip: 27k agent steps = 108k frames.
    assert chain.index("TimeLimit") < chain.index("AtariDT")
    assert env.spec.max_episode_steps == 27000
    assert env.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert all(np.array_equal(obs[0], obs[i]) for i in range(4))  # padded with the reset frame
    changed = 0
    for t in range(30):  # the stack slides: oldest first, newest last
        new, *_ = env.step(1 if t % 2 == 0 else 2)  # FIRE, RIGHT
        np.testing.assert_array_equal(new[:-1], obs[1:])
        changed += not np.array_equal(new[-1], obs[-1])
        obs = new
    assert changed > 5
    env.close()


def test_atari_life_loss_is_not_terminal():
    env = make_task_env("breakout-mixed")
    rng = np.random.default_rng(0)
    _, info = env.reset(seed=0)
    lives = info["lives"]
    assert lives == 5
    for _ in range(3000):
        _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
        if info["lives"] < lives:
            break
        assert not (terminated or truncated)
    assert info["lives"] == lives - 1
    assert not terminated and not truncated
    assert env.step(0)[2] is False  # and the episode goes on
    env.close()


def test_atari_time_limit_counts_agent_steps():
    env = make_task_env("pong-mixed", max_episode_steps=25)
    ale = env.unwrapped.ale
    env.reset(seed=1)
    noop_frames = ale.getEpisodeFrameNumber()
    assert 1 <= noop_frames <= 30
    steps, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(0)
        steps += 1
        assert not terminated
    assert steps == 25
    assert ale.getEpisodeFrameNumber() == noop_frames + 4 * 25
    env.close()


def test_atari_dt_refuses_frame_skip_and_sticky_actions():
    import ale_py

    gym.register_envs(ale_py)
    with pytest.raises(BenchError, match="frameskip=1"):
        AtariDT(gym.make("ALE/Pong-v5"))
    with pytest.raises(BenchError, match=r"repeat_action_probability=0\.0"):
        AtariDT(gym.make("ALE/Pong-v5", frameskip=1))


# -- Cheetah-dir ----------------------------------------------------------------------------


def test_cheetah_dir_reward_parts():
    for direction in (1.0, -1.0):
        env = CheetahDirEnv(direction=direction)
        _, info = env.reset(seed=0)
        assert info["direction"] == direction
        rng = np.random.default_rng(1)
        for _ in range(30):
            action = rng.uniform(-1, 1, size=6).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            assert obs.shape == (17,) and not terminated and not truncated
            ctrl = 0.05 * float(np.sum(np.square(action)))
            assert info["reward_run"] == pytest.approx(direction * info["x_velocity"])
            assert info["reward_ctrl"] == pytest.approx(-ctrl)
            assert reward == pytest.approx(direction * info["x_velocity"] - ctrl)
        env.close()


def test_cheetah_dir_forward_and_backward_have_opposite_run_terms():
    forward, backward = (
        make_task_env("cheetah-dir-expert"),
        make_task_env("cheetah-dir-expert", direction=-1.0),
    )
    assert (forward.unwrapped.direction, backward.unwrapped.direction) == (1.0, -1.0)
    obs_f, _, info_f, _ = _rollout(forward, seed=7, n_steps=40)
    obs_b, _, info_b, _ = _rollout(backward, seed=7, n_steps=40)
    np.testing.assert_array_equal(np.array(obs_f), np.array(obs_b))  # same physics
    run_f = np.array([i["reward_run"] for i in info_f])
    run_b = np.array([i["reward_run"] for i in info_b])
    assert np.abs(run_f).sum() > 0
    np.testing.assert_array_equal(run_f, -run_b)
    np.testing.assert_array_equal(
        [i["reward_ctrl"] for i in info_f], [i["reward_ctrl"] for i in info_b]
    )


@pytest.mark.parametrize("direction", [0.0, 0.5, 2, True, "forward", None])
def test_cheetah_dir_rejects_bad_directions(direction):
    with pytest.raises(BenchError, match=r"\+1 \(forward\) or -1 \(backward\)"):
        gym.make(CHEETAH_DIR_ID, direction=direction)


# -- determinism ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "task",
    ["hopper-medium-delayed", "cheetah-dir-forward-expert", "maze2d-medium", "door-expert"],
)
def test_same_seed_same_observations(task: str):
    runs = []
    for _ in range(2):
        env = gym.make(f"pldt_bench/{task}")
        obs, rewards, _, _ = _rollout(env, seed=11, n_steps=30)
        runs.append((np.array(obs), rewards))
        env.close()
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    env = gym.make(f"pldt_bench/{task}")
    other, _, _, _ = _rollout(env, seed=12, n_steps=30)
    assert not np.array_equal(runs[0][0], np.array(other))
    env.close()


def test_package_import_registered_the_tasks():
    # `import pldt_bench`, and nothing else, is what registers the ids. Checked in a fresh
    # interpreter: in this one test_register_all_twice_is_silent has called register_all itself
    # (before, this test passed with the import registering nothing).
    code = (
        "import gymnasium as gym, pldt_bench; "
        "env = gym.make('pldt_bench/hopper-medium-delayed'); names = []\n"
        "while isinstance(env, gym.Wrapper): names.append(type(env).__name__); env = env.env\n"
        "print(' '.join(names))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    chain = out.stdout.split()
    assert chain.index("DelayedReward") + 1 == chain.index("TimeLimit")  # the task's own env
    assert pldt_bench.environments.make_task_env is make_task_env
    env = make_task_env("hopper-medium-delayed")
    assert isinstance(env, DelayedReward) and isinstance(env.env, TimeLimit)
    env.close()


def test_the_known_mujoco_deprecation_warning_is_kept_off_stderr(capfd) -> None:
    import mujoco

    from pldt_bench.environments.registration import make_task_env

    env = make_task_env("halfcheetah-medium")  # half_cheetah.xml uses `settotalmass`
    env.reset(seed=0)
    env.close()
    mujoco.get_mju_user_warning()("some other MuJoCo warning")
    err = capfd.readouterr().err
    assert "settotalmass" not in err
    assert "WARNING: some other MuJoCo warning" in err  # every other warning still shows
