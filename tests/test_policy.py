"""Behaviour-policy file format: SB3 conversion, round trip, hash check, determinism."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from pldt_bench.data.policy import (
    BehaviourPolicy,
    Evaluation,
    PolicySpec,
    Provenance,
    from_sb3,
    list_policies,
    load_policy,
    read_metadata,
)
from pldt_bench.errors import DataError, UnknownIdError

torch.set_num_threads(1)


def _sb3(algo: str, env: gym.Env, **kw):
    import stable_baselines3 as sb3

    return getattr(sb3, algo)(env=env, seed=0, device="cpu", **kw)


def _box_env() -> gym.Env:
    # Asymmetric bounds so a wrong unscale (low/high mix-up) cannot pass by symmetry.
    class Box(gym.Env):
        observation_space = spaces.Box(-np.inf, np.inf, (5,), np.float32)
        action_space = spaces.Box(
            np.array([-2.0, 0.0], np.float32), np.array([1.0, 3.0], np.float32), dtype=np.float32
        )

        def reset(self, *, seed=None, options=None):
            return np.zeros(5, np.float32), {}

        def step(self, a):
            return np.zeros(5, np.float32), 0.0, False, False, {}

    return Box()


def _image_env() -> gym.Env:
    class Img(gym.Env):
        observation_space = spaces.Box(0, 255, (4, 84, 84), np.uint8)
        action_space = spaces.Discrete(6)

        def reset(self, *, seed=None, options=None):
            return np.zeros((4, 84, 84), np.uint8), {}

        def step(self, a):
            return np.zeros((4, 84, 84), np.uint8), 0.0, False, False, {}

    return Img()


@pytest.mark.parametrize("algo", ["SAC", "TD3"])
def test_from_sb3_continuous_matches_predict(algo, tmp_path):
    model = _sb3(algo, _box_env(), policy="MlpPolicy", policy_kwargs={"net_arch": [32, 32]})
    # Move the actor away from its near-zero initialisation so the actions span the box.
    with torch.no_grad():
        for p in model.policy.actor.parameters():
            p.mul_(8.0)
    policy = from_sb3(model)
    obs = np.random.default_rng(1).standard_normal((64, 5)).astype(np.float32)
    want, _ = model.predict(obs, deterministic=True)
    got = policy.act(obs, np.random.default_rng(0))
    assert got.dtype == np.float32 and got.shape == (64, 2)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert got[:, 0].min() >= -2.0 and got[:, 1].max() <= 3.0
    assert got[:, 1].min() < 1.0  # the second dimension really uses its own [0, 3] range
    # float16 weights: close, not equal
    policy.save(tmp_path / "p16", half=True)
    half = load_policy(tmp_path / "p16.json")
    np.testing.assert_allclose(half.act(obs, np.random.default_rng(0)), want, atol=2e-2)


@pytest.mark.parametrize("policy_name,env", [("MlpPolicy", "cartpole"), ("CnnPolicy", "image")])
def test_from_sb3_dqn_greedy_matches_predict(policy_name, env):
    environment = gym.make("CartPole-v1") if env == "cartpole" else _image_env()
    model = _sb3("DQN", environment, policy=policy_name, buffer_size=100)
    policy = from_sb3(model)
    rng = np.random.default_rng(2)
    if env == "cartpole":
        obs = rng.standard_normal((50, 4)).astype(np.float32)
    else:
        obs = rng.integers(0, 256, (8, 4, 84, 84), dtype=np.uint8)
    want, _ = model.predict(obs, deterministic=True)
    got = policy.act(obs, np.random.default_rng(0))
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)
    # Q-values themselves agree, not only the argmax
    with torch.no_grad():
        q_sb3 = model.policy.q_net(model.policy.obs_to_tensor(obs)[0])
        q_ours, _ = policy(torch.as_tensor(obs))
    np.testing.assert_allclose(q_ours.numpy(), q_sb3.numpy(), atol=1e-5)


def _toy(hidden: tuple[int, ...] = (16, 16)) -> BehaviourPolicy:
    torch.manual_seed(0)  # tests only: the network's initial weights
    spec = PolicySpec(
        kind="squashed_gaussian", obs_shape=(3,), n_actions=2, hidden=hidden,
        action_low=(-1.0, -0.5), action_high=(1.0, 0.5),
    )  # fmt: skip
    return BehaviourPolicy(
        spec,
        name="toy",
        provenance=Provenance("SAC", "Toy-v0", total_steps=1234, seed=7, wall_time_s=5.0),
        evaluation=Evaluation(
            return_mean=100.0,
            return_std=5.0,
            episodes=10,
            first_seed=0,
            env_id="Toy-v0",
            normalised_score=50.0,
            normalised_std=2.5,
        ),
    )


def test_round_trip_exact_and_metadata(tmp_path):
    policy = _toy()
    meta_path = policy.save(tmp_path / "toy")
    assert meta_path == tmp_path / "toy.json" and (tmp_path / "toy.safetensors").exists()
    assert not list(tmp_path.glob(".*tmp*"))  # no temp files left behind
    loaded = load_policy(tmp_path / "toy")
    obs = np.random.default_rng(0).standard_normal((20, 3)).astype(np.float32)
    for kw in ({}, {"deterministic": False}, {"noise_std": 0.3}):
        a = policy.act(obs, np.random.default_rng(5), **kw)
        b = loaded.act(obs, np.random.default_rng(5), **kw)
        np.testing.assert_array_equal(a, b)
    meta = read_metadata(meta_path)
    assert meta["format_version"] == 1 and meta["kind"] == "squashed_gaussian"
    assert meta["provenance"]["total_steps"] == 1234 and meta["provenance"]["seed"] == 7
    assert meta["evaluation"]["return_mean"] == 100.0 and meta["evaluation"]["episodes"] == 10
    assert meta["weights"]["sha256"].startswith("sha256:")
    assert loaded.evaluation.normalised_score == 50.0 and loaded.spec == policy.spec


def test_half_precision_file_is_smaller(tmp_path):
    policy = _toy(hidden=(256, 256))
    policy.save(tmp_path / "f32")
    policy.save(tmp_path / "f16", half=True)
    s32 = (tmp_path / "f32.safetensors").stat().st_size
    s16 = (tmp_path / "f16.safetensors").stat().st_size
    assert s16 < 0.6 * s32
    assert read_metadata(tmp_path / "f16.json")["weights"]["dtype"] == "float16"


def test_sampling_is_deterministic_for_a_seed_and_varies_across_seeds():
    policy = _toy()
    obs = np.zeros((4, 3), np.float32)
    a = policy.act(obs, np.random.default_rng(0), deterministic=False)
    b = policy.act(obs, np.random.default_rng(0), deterministic=False)
    c = policy.act(obs, np.random.default_rng(1), deterministic=False)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    # deterministic acting ignores the rng and gives one action per identical row
    d = policy.act(obs, np.random.default_rng(3))
    assert np.all(d == d[0])
    # bounds hold under large noise
    e = policy.act(np.ones((100, 3), np.float32), np.random.default_rng(0), noise_std=10.0)
    assert e[:, 1].min() >= -0.5 and e[:, 1].max() <= 0.5


def test_epsilon_greedy_rate():
    torch.manual_seed(0)
    policy = BehaviourPolicy(PolicySpec(kind="q_mlp", obs_shape=(2,), n_actions=4, hidden=(8,)))
    obs = np.zeros((20000, 2), np.float32)
    greedy = policy.act(obs, np.random.default_rng(0))
    assert np.all(greedy == greedy[0])
    eps = policy.act(obs, np.random.default_rng(0), epsilon=0.2)
    # P(action != greedy) = ε · 3/4 = 0.15
    assert abs(np.mean(eps != greedy[0]) - 0.15) < 0.01
    np.testing.assert_array_equal(eps, policy.act(obs, np.random.default_rng(0), epsilon=0.2))


def test_corrupt_and_mismatched_files(tmp_path):
    _toy().save(tmp_path / "a")
    w = tmp_path / "a.safetensors"
    data = bytearray(w.read_bytes())
    data[-3] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(DataError, match="sha256 mismatch"):
        load_policy(tmp_path / "a.json")
    # weights of another architecture under a correct hash
    other = BehaviourPolicy(
        PolicySpec(kind="deterministic", obs_shape=(3,), n_actions=2, hidden=(8,),
                   action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    )  # fmt: skip
    other.save(tmp_path / "b")
    meta = json.loads((tmp_path / "b.json").read_text())
    meta["spec"]["hidden"] = [16]
    (tmp_path / "b.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="does not match") as info:
        load_policy(tmp_path / "b.json")
    assert "\n" not in str(info.value)
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        load_policy(tmp_path / "c.json")
    with pytest.raises(DataError, match="no policy metadata"):
        load_policy(tmp_path / "missing.json")
    (tmp_path / "b.safetensors").unlink()
    with pytest.raises(DataError, match="missing"):
        load_policy(tmp_path / "b.json")


def test_unknown_name_and_listing(tmp_path, monkeypatch):
    import pldt_bench.data.policy_meta as mod  # where the shipped policies' folder is decided

    _toy().save(tmp_path / "hopper-toy")
    monkeypatch.setattr(mod, "policies_dir", lambda: tmp_path)
    assert list_policies() == ["hopper-toy"]
    assert load_policy("hopper-toy").name == "hopper-toy"
    with pytest.raises(UnknownIdError, match="did you mean 'hopper-toy'"):
        load_policy("hoper-toy")


def test_bad_observation_shape_names_the_problem():
    with pytest.raises(DataError, match="another task"):
        _toy().act(np.zeros((2, 4), np.float32), np.random.default_rng(0))


def _summed_backwards(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every nn.Linear add its products in reverse order: the same sum, other rounding, as
    another CPU's matrix-product kernel would give."""
    linear = torch.nn.functional.linear

    def backwards(x, weight, bias=None):
        return linear(x.flip(-1), weight.flip(-1), bias)

    monkeypatch.setattr(torch.nn.functional, "linear", backwards)


@pytest.mark.parametrize("kind", ["squashed_gaussian", "deterministic"])
def test_actions_do_not_depend_on_the_summation_order(monkeypatch, kind):
    torch.manual_seed(3)
    spec = PolicySpec(kind=kind, obs_shape=(17,), n_actions=6, hidden=(256, 256),
                      action_low=(-1.0,) * 6, action_high=(1.0,) * 6)  # fmt: skip
    policy = BehaviourPolicy(spec)
    obs = np.random.default_rng(0).standard_normal((4000, 17)).astype(np.float32) * 3
    with torch.no_grad():
        raw = policy(torch.as_tensor(obs))[0].numpy()
    kw = {"deterministic": False, "noise_std": 0.1} if kind == "squashed_gaussian" else {}
    want = policy.act(obs, np.random.default_rng(1), **kw)
    _summed_backwards(monkeypatch)
    with torch.no_grad():
        raw_backwards = policy(torch.as_tensor(obs))[0].numpy()
    # The test can fail: in float32 the two orders do give other numbers ...
    assert not np.array_equal(raw, raw_backwards)
    # ... and act() (float64, rounded to ACTION_GRID) gives the same actions all the same.
    np.testing.assert_array_equal(policy.act(obs, np.random.default_rng(1), **kw), want)


def test_greedy_actions_do_not_depend_on_float32_rounding(monkeypatch):
    """Near-ties between Q-values are where another CPU's float32 rounding could pick another
    action: act() settles them in float64."""
    torch.manual_seed(4)
    policy = BehaviourPolicy(PolicySpec(kind="q_mlp", obs_shape=(8,), n_actions=4, hidden=(64,)))
    with torch.no_grad():  # actions 0 and 1 tie up to 1e-6 in every state
        policy.head.weight[1] = policy.head.weight[0]
        policy.head.bias[1] = policy.head.bias[0] + 1e-6
    obs = np.random.default_rng(0).standard_normal((4000, 8)).astype(np.float32)
    want = policy.act(obs, np.random.default_rng(1), epsilon=0.01)
    want_greedy = policy.act(obs, np.random.default_rng(1))
    linear = torch.nn.functional.linear
    noise = torch.Generator().manual_seed(0)

    def another_cpu(x, weight, bias=None):  # float32: errors of 1e-5; float64: another order
        if x.dtype == torch.float32:
            y = linear(x, weight, bias)
            return y * (1 + 1e-5 * torch.randn(y.shape, generator=noise))
        return linear(x.flip(-1), weight.flip(-1), bias)

    monkeypatch.setattr(torch.nn.functional, "linear", another_cpu)
    with torch.no_grad():  # the test can fail: a plain float32 argmax does change ...
        plain = policy(torch.as_tensor(obs))[0].numpy().argmax(axis=1)
    assert np.mean(plain != want_greedy) > 0.05
    # ... act()'s does not
    np.testing.assert_array_equal(policy.act(obs, np.random.default_rng(1), epsilon=0.01), want)
