"""Zoo training jobs: stop on SIGTERM + resume, snapshot metadata, replay episode boundaries."""

from __future__ import annotations

import json
import signal
from dataclasses import replace as dataclasses_replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.policy import load_policy, read_metadata
from pldt_bench.errors import BenchError
from pldt_bench.zoo.config import JobConfig
from pldt_bench.zoo.envs import ZooEnv, normalised
from pldt_bench.zoo.job import Job
from pldt_bench.zoo.quality import quality_of
from pldt_bench.zoo.replay import reexport_replay
from pldt_bench.zoo.ship import ship, ship_stages, stage_snapshots

torch.set_num_threads(1)

TOY_ID = "pldt_test/ToyWalk-v0"
BOUND, LIMIT = 2.0, 10


class ToyWalk(gym.Env):
    """x ← x + a; reward 1 per step; terminated when |x| > BOUND; a TimeLimit of LIMIT steps.

    Deterministic given the actions, so a recorded episode can be replayed exactly, and random
    actions give a mix of terminations (|x| left the bound) and truncations (time limit)."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(1, np.float32)
        return self.x.copy(), {}

    def step(self, action):
        self.x = (self.x + np.asarray(action, np.float32)).astype(np.float32)
        return self.x.copy(), 1.0, bool(abs(self.x[0]) > BOUND), False, {}


if TOY_ID not in gym.registry:
    gym.register(TOY_ID, entry_point=ToyWalk, max_episode_steps=LIMIT)

# References chosen so a policy that survives all 10 steps (return 10) scores 100/3.
TOY = ZooEnv(
    name="toywalk", family="test", env_id=TOY_ID, env_kwargs={}, max_episode_steps=LIMIT,
    ref_min=0.0, ref_max=30.0, ref_source="test references",
)  # fmt: skip
FAST = {"learning_starts": 100, "batch_size": 32, "net_arch": [16, 16]}


def _config(**kw) -> JobConfig:
    base = dict(env="toywalk", algorithm="TD3", seed=3, eval_every=100, eval_episodes=10,
                checkpoint_every_s=3600.0, hyperparameters=FAST, run="toy")  # fmt: skip
    return JobConfig(**{**base, **kw})


def _trained(cfg: JobConfig) -> Job:
    """A toy run started from scratch and trained to cfg.total_steps (quietly)."""
    job = Job(cfg, zenv=TOY, log=lambda m: None)
    job.start(resume=False)
    job.run()
    return job


def _replay_check(es: EpisodeSet) -> None:
    """Every recorded episode replays exactly in ToyWalk, and ends the way its flags say."""
    assert not np.any(es.terminated & es.truncated)
    for i in range(es.n_episodes):
        ep = es.episode(i)
        x = np.concatenate([ep.observations, ep.final_observation[None]])
        np.testing.assert_allclose(x[1:], x[:-1] + ep.actions, atol=1e-6)
        np.testing.assert_array_equal(ep.rewards, 1.0)
        if ep.terminated:
            assert abs(ep.final_observation[0]) > BOUND
        elif len(ep) == LIMIT:
            assert abs(x[:, 0]).max() <= BOUND  # a timeout, not a terminal


@pytest.mark.slow
def test_stop_on_sigterm_then_resume_continues_steps(tmp_path, monkeypatch):
    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path))
    # medium_score out of reach: the recorder stays on across the stop and the resume
    cfg = _config(total_steps=300, medium_score=1e9)

    def log_and_kill(msg: str) -> None:
        if msg.startswith("eval @ 200"):
            signal.raise_signal(signal.SIGTERM)  # as `kill PID` would

    job = Job(cfg, zenv=TOY, log=log_and_kill)
    job.start(resume=False)
    state = job.run()
    stopped_at = state["steps"]
    assert state["status"] == "stopped" and 200 <= stopped_at < 300
    assert [e["steps"] for e in state["evaluations"]] == [100, 200]
    assert (tmp_path / "zoo" / "toy" / state["checkpoint"] / "model.zip").exists()

    with pytest.raises(BenchError, match="already exists"):
        Job(cfg, zenv=TOY, log=lambda m: None).start(resume=False)
    with pytest.raises(BenchError, match="different settings"):
        Job(_config(total_steps=300, medium_score=1e9, seed=4, run="toy"), zenv=TOY).start(
            resume=True
        )

    job2 = Job(cfg, zenv=TOY, log=lambda m: None)
    job2.start(resume=True)
    assert job2.model.num_timesteps == stopped_at
    state2 = job2.run()
    assert state2["status"] == "finished" and state2["steps"] == 300
    assert [e["steps"] for e in state2["evaluations"]] == [100, 200, 300]
    rows = (tmp_path / "zoo" / "toy" / "eval.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3
    assert state2["wall_time_s"] > state["wall_time_s"]
    # recorded transitions: every step except the one dropped at the stop, split into chunks
    chunks = [EpisodeSet.load_npz(tmp_path / "zoo" / "toy" / c) for c in state2["replay_chunks"]]
    es = EpisodeSet.concatenate(chunks)
    assert es.n_steps == 300 - 1
    assert es.terminated.any() and es.truncated.any()
    _replay_check(es)


@pytest.mark.slow
def test_medium_snapshot_replay_export_and_ship(tmp_path, monkeypatch):
    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path))
    # learning starts at step 100, so the first evaluation sees the initial actor: near-zero
    # actions, all 10 steps survived, return 10 → normalised 33.3 ≥ medium_score 30.
    cfg = _config(total_steps=1000, quality="medium", medium_score=30.0)
    job = Job(cfg, zenv=TOY, log=lambda m: None)
    job.start(resume=False)
    state = job.run()
    assert state["status"] == "finished"
    assert state["medium"]["steps"] == 100 and state["steps"] <= 101  # stopped after medium
    assert state["medium"]["normalised"] == pytest.approx(normalised(10.0, TOY), abs=0.01)
    run = tmp_path / "zoo" / "toy"
    es = EpisodeSet.load_npz(run / "medium-replay.npz")
    assert es.n_steps == 100  # every transition from step 1 to the medium snapshot
    assert es.metadata["until_step"] == 100 and es.metadata["algorithm"] == "TD3"
    _replay_check(es)
    assert es.truncated[-1]  # the episode open at the medium snapshot is cut, not terminal
    again = EpisodeSet.load_npz(reexport_replay("toy", tmp_path / "replay.npz"))
    assert again.checksum() == es.checksum() and again.observations.dtype == np.float32

    snap = run / (state["medium"]["snapshot"] + ".json")
    meta = read_metadata(snap)
    prov, ev = meta["provenance"], meta["evaluation"]
    assert prov["algorithm"] == "TD3" and prov["total_steps"] == 100 and prov["seed"] == 3
    assert (
        prov["wall_time_s"] >= 0 and "stable_baselines3" in prov["versions"]
    )  # a toy run can round to 0.0 s
    assert ev["episodes"] == 10 and ev["return_mean"] == 10.0 and ev["return_std"] == 0.0
    assert ev["normalised_score"] == pytest.approx(100 / 3)

    out = tmp_path / "ship"
    with pytest.raises(BenchError, match="claims expert"):
        ship(snap, "toy-expert", out_dir=out, episodes=10)
    path = ship(snap, "toy-medium", out_dir=out, episodes=10)
    shipped = load_policy(path)
    assert shipped.name == "toy-medium" and shipped.evaluation.return_mean == 10.0
    assert read_metadata(path)["weights"]["dtype"] == "float16"  # same return at half size


def test_quality_levels():
    assert quality_of(95.0) == "expert" and quality_of(40.0) == "medium"
    assert quality_of(10.0) is None and quality_of(75.0) is None and quality_of(None) is None
    hopper = ZooEnv("hopper", "mujoco", "Hopper-v5", {}, 1000, -20.272305, 3234.3, "D4RL")
    assert normalised(3234.3, hopper) == pytest.approx(100.0)
    assert normalised(-20.272305, hopper) == pytest.approx(0.0)


def test_config_json_round_trip_and_bad_hyperparameter(tmp_path, monkeypatch):
    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path))
    job = Job(_config(total_steps=10, hyperparameters={**FAST, "no_such_knob": 1}), zenv=TOY)
    with pytest.raises(BenchError, match="no_such_knob"):
        job.start(resume=False)
    assert not (tmp_path / "zoo" / "toy").exists()  # bad settings leave no run folder
    with pytest.raises(BenchError, match="no run to resume"):
        Job(_config(total_steps=10), zenv=TOY).start(resume=True)
    cfg = json.loads(json.dumps(_config().__dict__, default=dict))
    assert cfg["algorithm"] == "TD3"


def test_cli_show_list_and_help(tmp_path, monkeypatch, capsys):
    import argparse

    import pldt_bench.data.policy_meta as policy_mod  # decides where shipped policies live
    from pldt_bench.cli.zoo import main, register

    parser = argparse.ArgumentParser(prog="pldt-bench")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["policies", "train", "hopper", "--steps", "5", "--resume"])
    assert args.func.__name__ == "_train" and args.steps == 5 and args.resume

    monkeypatch.setattr(policy_mod, "policies_dir", lambda: tmp_path)
    assert main(["policies", "list"]) == 0
    assert "no shipped policies" in capsys.readouterr().out
    assert main(["policies", "show", "nope"]) == 2
    assert "unknown policy 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["policies", "evaluate", "--help"])
    assert "--episodes" in capsys.readouterr().out


@pytest.mark.slow
def test_park_then_resume_on_a_machine_without_the_run(tmp_path, monkeypatch):
    """A parked run resumes from the repository alone: networks and optimisers exactly, counters,
    evaluations and recording kept, the buffer refilled by acting; a corrupt park is refused."""
    import shutil

    from pldt_bench.errors import DataError
    from pldt_bench.zoo import park as parking

    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("PLDT_BENCH_CATALOG", str(tmp_path / "catalog"))
    monkeypatch.setattr(parking, "REFILL_STEPS", 40)
    cfg = _config(total_steps=200, medium_score=1e9)
    job = _trained(cfg)
    before = {k: v.clone() for k, v in job.model.policy.state_dict().items()}
    adam = job.model.critic.optimizer.state_dict()["state"][0]["exp_avg"].clone()
    n_updates = job.model._n_updates

    # an evaluation made after the last checkpoint (state.json runs ahead) is not parked
    run = tmp_path / "home" / "zoo" / "toy"
    live = json.loads((run / "state.json").read_text())
    live["evaluations"].append({**live["evaluations"][-1], "steps": 250})
    (run / "state.json").write_text(json.dumps(live))
    with open(run / "eval.csv", "a") as f:
        f.write("250,1.0,1.0,0.0,10,3.3,snapshots/none\n")

    out = Job(cfg, zenv=TOY, log=lambda m: None).park()
    assert out == tmp_path / "catalog" / "datasets" / "zoo-runs" / "toy"
    parked = json.loads((out / "state.json").read_text())
    assert parked["parked"]["steps"] == 200 and parked["checkpoint"] is None
    assert [e["steps"] for e in parked["evaluations"]] == [100, 200]
    assert len((out / "eval.csv").read_text().splitlines()) == 1 + 2
    assert (out / f"{parked['best']['snapshot']}.safetensors").exists()
    assert not list(out.glob("ckpt-*")) and not list(out.rglob("*.pkl"))  # nothing local-only

    shutil.rmtree(tmp_path / "home")  # a new machine: only the repository is there
    cfg2 = _config(total_steps=300, medium_score=1e9)
    job2 = Job(cfg2, zenv=TOY, log=lambda m: None)
    job2.start(resume=True)
    for k, v in job2.model.policy.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)  # refilling does not update
    torch.testing.assert_close(
        job2.model.critic.optimizer.state_dict()["state"][0]["exp_avg"], adam, rtol=0, atol=0
    )
    assert job2.model._n_updates == n_updates
    assert job2.model.num_timesteps == 240 and job2.model.replay_buffer.size() == 40
    assert job2.state["unparked"][0]["steps"] == 200
    state = job2.run()
    assert state["status"] == "finished" and state["steps"] == 300
    assert [e["steps"] for e in state["evaluations"]] == [100, 200, 300]
    # the recording continued through the refill: every transition replays exactly
    chunks = [EpisodeSet.load_npz(tmp_path / "home" / "zoo" / "toy" / c)
              for c in state["replay_chunks"]]  # fmt: skip
    es = EpisodeSet.concatenate(chunks)
    assert es.n_steps >= 290
    _replay_check(es)

    # a truncated checkpoint is refused with the fix named, and nothing is left half-made
    Job(cfg2, zenv=TOY, log=lambda m: None).park()
    w = out / "checkpoint.safetensors"
    w.write_bytes(w.read_bytes()[:-100])
    shutil.rmtree(tmp_path / "home")
    with pytest.raises(DataError, match="sha256"):
        Job(cfg2, zenv=TOY, log=lambda m: None).start(resume=True)
    assert not (tmp_path / "home" / "zoo" / "toy").exists()  # no half-made local run


# ---------------------------------------------------------------- reference scores
def _still_cheetah(tmp_path, env_kwargs: dict) -> object:
    """A deterministic policy that always outputs zero torque on Cheetah-dir: no control cost,
    so it beats uniform random actions (which pay 0.05·|a|² every step)."""
    from pldt_bench.data.policy import BehaviourPolicy, PolicySpec, Provenance

    spec = PolicySpec(
        kind="deterministic", obs_shape=(17,), n_actions=6, hidden=(4,),
        action_low=(-1.0,) * 6, action_high=(1.0,) * 6,
    )  # fmt: skip
    policy = BehaviourPolicy(
        spec, name="still",
        provenance=Provenance("scripted", "pldt_bench/CheetahDir-v0", env_kwargs=env_kwargs),
    )  # fmt: skip
    with torch.no_grad():
        for p in policy.parameters():
            p.zero_()
    return policy.save(tmp_path / "still")


def _as_placeholders(path) -> None:
    """Turn every env table's measured references in `path` back into placeholders."""
    import re

    text = re.sub(r"^ref_(min|max) = .*\n", "", path.read_text(), flags=re.M)
    text = re.sub(r'^ref_status = "measured"$', 'ref_status = "placeholder"', text, flags=re.M)
    text = re.sub(
        r'^ref_source = "measured .*"$', 'ref_source = "to be measured"', text, flags=re.M
    )
    path.write_text(text)


def test_reference_measures_random_and_expert_and_writes_only_its_table(tmp_path, monkeypatch):
    import difflib
    import shutil

    from pldt_bench.catalog import get_task, registry
    from pldt_bench.cli import main
    from pldt_bench.errors import DataError
    from pldt_bench.paths import catalog_dir
    from pldt_bench.zoo.reference import Reference, average, measure, write_reference

    still = _still_cheetah(tmp_path, {"direction": 1.0})
    ref = measure("cheetah_dir_forward", still, episodes=3)
    assert ref.ref_min < -5.0 < ref.ref_max <= 1.0  # random pays ~0.1 per step in torques
    assert measure("cheetah_dir_forward", still, episodes=3) == ref  # seeded: same numbers

    with pytest.raises(DataError, match="not on cheetah_dir_backward"):
        measure("cheetah_dir_backward", still, episodes=1)
    assert main(["policies", "reference", "cheetah_dir_fwd", "--expert", str(still)]) == 2

    catalog = tmp_path / "catalog"
    shutil.copytree(catalog_dir("envs"), catalog / "envs")
    _as_placeholders(catalog / "envs" / "cheetah_dir.toml")  # as before the zoo measured them
    monkeypatch.setenv("PLDT_BENCH_CATALOG", str(catalog))
    registry.cache_clear()
    try:
        before = (catalog / "envs" / "cheetah_dir.toml").read_text()
        path = write_reference(ref)
        after = path.read_text()
        diff = list(difflib.ndiff(before.splitlines(), after.splitlines()))
        removed = [x[2:] for x in diff if x.startswith("- ")]
        added = [x[2:] for x in diff if x.startswith("+ ")]
        assert len(removed) == 2 and all(x.startswith("ref_") for x in removed)  # status, source
        assert [x.split(" =")[0] for x in added] == list(
            ("ref_min", "ref_max", "ref_status", "ref_source")
        )
        reference = get_task("cheetah-dir-forward-expert").reference
        assert reference.ready and reference.status == "measured"
        assert (reference.min, reference.max) == (round(ref.ref_min, 6), round(ref.ref_max, 6))
        assert "placeholder" in str(get_task("cheetah-dir-backward-expert").reference.status)
        assert write_reference(ref).read_text() == after  # idempotent: the lines are replaced
        # the multi-direction env: the mean of the two directions' measured references
        with pytest.raises(DataError, match="cheetah_dir_backward has no measured references"):
            average("cheetah_dir_multi", ["cheetah_dir_forward", "cheetah_dir_backward"])
        back = Reference("cheetah_dir_backward", -12.0, 900.0, 30.0, 20.0, "b", 100)
        write_reference(back)
        assert main(["policies", "reference", "cheetah_dir_multi", "--average-of",
                     "cheetah_dir_forward", "cheetah_dir_backward", "--write"]) == 0  # fmt: skip
        multi = get_task("cheetah-dir-expert").reference
        assert multi.ready and multi.min == pytest.approx(
            (ref.ref_min + back.ref_min) / 2, abs=1e-6
        )
        assert multi.max == pytest.approx((ref.ref_max + back.ref_max) / 2, abs=1e-6)
        after = path.read_text()
        # a layout the line rewrite cannot handle is refused, naming the real file, unchanged
        odd = after.replace("[env.cheetah_dir_backward]", "  [env.cheetah_dir_backward]")
        path.write_text(odd)
        with pytest.raises(
            DataError, match=r"could not rewrite \[env.cheetah_dir_forward\] in .*cheetah_dir.toml"
        ):
            write_reference(ref)
        assert path.read_text() == odd
    finally:
        registry.cache_clear()


# ---------------------------------------------------------------- fine-tuning from a parked run
@pytest.fixture()
def parked_toy(tmp_path, monkeypatch) -> Job:
    """A 200-step toy run, parked; its home and catalogue in tmp_path; a 40-step refill."""
    from pldt_bench.zoo import park as parking

    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("PLDT_BENCH_CATALOG", str(tmp_path / "catalog"))
    monkeypatch.setattr(parking, "REFILL_STEPS", 40)
    source = _trained(_config(total_steps=200, medium_score=1e9))
    source.park()
    return source


def test_init_from_a_parked_run_starts_from_its_networks(tmp_path, parked_toy):
    """--init-from: the new run's networks and optimiser moments are the parked run's, its
    steps start at 0 with a refill of the inherited actor, and the provenance says so."""
    from pldt_bench.errors import UnknownIdError

    source = parked_toy
    parked_actor = {k: v.clone() for k, v in source.model.actor.state_dict().items()}
    adam = source.model.critic.optimizer.state_dict()["state"][0]["exp_avg"].clone()

    cfg = _config(run="tuned", total_steps=200, init_from="toy", medium_score=1e9)
    job = Job(cfg, zenv=TOY, log=lambda m: None)
    job.start(resume=False)
    for k, v in job.model.actor.state_dict().items():
        torch.testing.assert_close(v, parked_actor[k], rtol=0, atol=0)  # refilling learns nothing
    torch.testing.assert_close(
        job.model.critic.optimizer.state_dict()["state"][0]["exp_avg"], adam, rtol=0, atol=0
    )
    assert job.model.num_timesteps == 40 and job.model._n_updates == 0
    assert job.model.replay_buffer.size() == 40 and job.model.learning_starts == 40
    assert job.state["init_from"]["run"] == "toy" and job.state["init_from"]["steps"] == 200
    state = job.run()
    assert state["status"] == "finished"
    assert [e["steps"] for e in state["evaluations"]] == [100, 200]
    assert job.model._n_updates > 0  # it trained after the refill
    hp = job.provenance().hyperparameters
    assert hp["init_from"] == {"run": "toy", "steps": 200, "env_id": TOY_ID}

    with pytest.raises(UnknownIdError, match="park it first"):
        Job(_config(run="x", init_from="nope"), zenv=TOY, log=lambda m: None).start(resume=False)
    with pytest.raises(BenchError, match="pass --algo TD3"):
        Job(_config(run="y", algorithm="SAC", init_from="toy"), zenv=TOY,
            log=lambda m: None).start(resume=False)  # fmt: skip
    assert not (tmp_path / "home" / "zoo" / "x").exists()
    assert not (tmp_path / "home" / "zoo" / "y").exists()


def test_an_init_from_run_resumes_parks_and_survives_an_interrupted_refill(
    tmp_path, monkeypatch, parked_toy
):
    """A fine-tuning run resumes (locally and unparked) without repeating --init-from; a run
    stopped during its refill inherits again instead of restarting from scratch; a refused
    unpark leaves no local folder behind."""
    import shutil

    from pldt_bench.zoo import park as parking

    # stopped during the refill: the resume inherits again
    real_refill = parking.refill

    def stop(*a, **kw):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(parking, "refill", stop)
    tuned = _config(run="tuned", total_steps=200, init_from="toy", medium_score=1e9)
    with pytest.raises(KeyboardInterrupt):
        Job(tuned, zenv=TOY, log=lambda m: None).start(resume=False)
    monkeypatch.setattr(parking, "refill", real_refill)
    again = Job(_config(run="tuned", total_steps=200, medium_score=1e9), zenv=TOY,
                log=lambda m: None)  # fmt: skip
    again.start(resume=True)  # without --init-from: taken from the run's config
    assert again.state["init_from"]["run"] == "toy" and again.model.learning_starts == 40
    assert again.model.num_timesteps == 40 and again.model._n_updates == 0
    again.run()
    again.park()

    # a new machine: unparked without --init-from, it continues where it was parked
    shutil.rmtree(tmp_path / "home")
    wrong = _config(run="tuned", total_steps=300, medium_score=1e9, seed=4)
    with pytest.raises(BenchError, match="different settings"):
        Job(wrong, zenv=TOY, log=lambda m: None).start(resume=True)
    assert not (tmp_path / "home" / "zoo" / "tuned").exists()  # nothing half-unparked
    back = Job(_config(run="tuned", total_steps=300, medium_score=1e9), zenv=TOY,
               log=lambda m: None)  # fmt: skip
    back.start(resume=True)
    assert back.model.num_timesteps == 240 and back.model.learning_starts == 40
    assert back.config.init_from == "toy" and back.state["init_from"]["steps"] == 200
    assert back.run()["steps"] == 300


# ---------------------------------------------------------------- Atari stages, DQN networks
def test_stage_snapshots_spread_from_early_to_final_in_training_order():
    from pldt_bench.errors import DataError

    evals = [{"steps": s, "snapshot": f"s{s}"} for s in range(100, 1001, 100)]
    picked = stage_snapshots(list(reversed(evals)), 5)  # any order in, training order out
    assert [e["steps"] for e in picked] == [200, 400, 600, 800, 1000]
    # crowded early snapshots: still distinct, ordered, and the last one is the final play
    crowded = [{"steps": s} for s in (10, 20, 30, 40, 1000)]
    assert [e["steps"] for e in stage_snapshots(crowded, 3)] == [30, 40, 1000]
    assert [e["steps"] for e in stage_snapshots(crowded, 5)] == [10, 20, 30, 40, 1000]
    with pytest.raises(DataError, match="fewer than --stages 6"):
        stage_snapshots(crowded, 6)
    with pytest.raises(BenchError, match="--stages must be >= 1"):
        stage_snapshots(crowded, 0)
    # before learning starts every snapshot is the initial network: one stage of them at most
    assert [e["steps"] for e in stage_snapshots(evals, 5, learning_starts=450)] == [
        400, 500, 600, 800, 1000,
    ]  # fmt: skip
    with pytest.raises(DataError, match="fewer than --stages 5"):
        stage_snapshots(evals, 5, learning_starts=750)


@pytest.mark.slow
def test_ship_stages_ships_one_run_as_numbered_policies(tmp_path, monkeypatch):
    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path))
    _trained(_config(total_steps=400, medium_score=1e9))
    out = tmp_path / "ship"
    with pytest.raises(BenchError, match="--episodes must be >= 10"):
        ship_stages("toy", "toy-stage", stages=2, episodes=5, out_dir=out)
    paths = ship_stages("toy", "toy-stage", stages=2, episodes=10, out_dir=out)
    metas = [read_metadata(p) for p in paths]
    assert [m["name"] for m in metas] == ["toy-stage-1", "toy-stage-2"]
    assert [m["provenance"]["total_steps"] for m in metas] == [200, 400]
    assert metas[0]["notes"].startswith("stage 1 of 2 of run toy: its snapshot at step 200")
    assert all(m["evaluation"]["episodes"] == 10 for m in metas)
    assert sorted(p.name for p in out.glob("*.json")) == ["toy-stage-1.json", "toy-stage-2.json"]


def test_dqn_cnn_has_the_configured_feature_size_and_exports(tmp_path, monkeypatch):
    """The Atari DQN's fully connected layer is features_dim wide (256 by default: the shipped
    mixtures' weight budget) and from_sb3 exports it; the key is refused for TD3."""
    from pldt_bench.data.policy import from_sb3
    from pldt_bench.zoo.envs import zoo_env

    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path))
    hp = {"buffer_size": 100, "learning_starts": 10}
    job = Job(JobConfig(env="breakout", algorithm="DQN", hyperparameters=hp, run="b"))
    model = job._new_model()
    assert model.policy.q_net.features_extractor.features_dim == 256
    policy = from_sb3(model)
    assert policy.spec.kind == "q_cnn" and policy.spec.hidden == (256,)
    n_params = sum(t.numel() for t in policy.state_dict().values())
    convs = (4 * 32 * 8 * 8 + 32) + (32 * 64 * 4 * 4 + 64) + (64 * 64 * 3 * 3 + 64)
    assert n_params == convs + 3136 * 256 + 256 + 256 * 4 + 4  # Breakout: 4 actions
    obs = torch.as_tensor(np.random.default_rng(0).integers(0, 256, (2, 4, 84, 84), np.uint8))
    with torch.no_grad():
        torch.testing.assert_close(policy(obs)[0], model.policy.q_net(obs), rtol=1e-5, atol=1e-5)
    wide = Job(JobConfig(env="breakout", algorithm="DQN", run="w",
                         hyperparameters={**hp, "features_dim": 512}))  # fmt: skip
    assert wide._new_model().policy.q_net.features_extractor.features_dim == 512
    zenv = zoo_env("hopper")
    td3 = Job(JobConfig(env="hopper", hyperparameters={"features_dim": 64}, run="t"), zenv=zenv)
    with pytest.raises(BenchError, match="features_dim is the size of DQN's CNN"):
        td3._new_model()


def test_zoo_environments_keep_the_catalogue_time_limit():
    """AdroitHandPen-v1 registers 200-step episodes; D4RL's pen (and its references) 100: the
    zoo's training and evaluation environments use the catalogue's 100."""
    from pldt_bench.zoo.envs import env_factory, zoo_env

    for train in (True, False):
        env = env_factory(zoo_env("pen"), train=train)()
        env.reset(seed=0)
        steps, done = 0, False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            steps, done = steps + 1, terminated or truncated
        assert (steps, truncated) == (100, True)
        env.close()


@pytest.mark.slow
def test_a_resumed_run_may_take_snapshots_more_often(tmp_path, monkeypatch):
    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path))
    _trained(_config(total_steps=200, medium_score=1e9))
    denser = _config(total_steps=300, eval_every=50, medium_score=1e9)
    again = Job(denser, zenv=TOY, log=lambda m: None)
    again.start(resume=True)
    state = again.run()
    assert [e["steps"] for e in state["evaluations"]] == [100, 200, 250, 300]


@pytest.mark.slow
def test_a_parked_dqn_run_resumes_with_its_networks_and_counters(tmp_path, monkeypatch):
    """Atari DQN runs park and unpark like TD3 ones: Q-network, target and Adam moments equal,
    and _n_calls (the phase of the target-network updates) carried over."""
    import shutil

    from pldt_bench.zoo import park as parking

    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("PLDT_BENCH_CATALOG", str(tmp_path / "catalog"))
    monkeypatch.setattr(parking, "REFILL_STEPS", 20)
    hp = {"buffer_size": 500, "learning_starts": 100, "target_update_interval": 64}
    cfg = JobConfig(env="breakout", algorithm="DQN", total_steps=300, eval_every=10_000,
                    quality="stages", hyperparameters=hp, run="b")  # fmt: skip
    job = Job(cfg, log=lambda m: None)
    job.start(resume=False)
    job.run()
    job.park()
    q = {k: v.clone() for k, v in job.model.policy.state_dict().items()}
    adam = job.model.policy.optimizer.state_dict()["state"][0]["exp_avg"].clone()
    n_calls = job.model._n_calls
    assert n_calls >= 300 - 1

    shutil.rmtree(tmp_path / "home")  # another machine: only the parked folder
    again = Job(dataclasses_replace(cfg, total_steps=320), log=lambda m: None)
    again.start(resume=True)
    restored = again.model.policy.state_dict()
    assert all(torch.equal(restored[k], v) for k, v in q.items())  # q_net and q_net_target
    assert torch.equal(again.model.policy.optimizer.state_dict()["state"][0]["exp_avg"], adam)
    assert again.model._n_calls == n_calls  # the refill acts without calling _on_step
    assert again.model.num_timesteps == job.model.num_timesteps + 20


@pytest.mark.slow
def test_an_evaluation_cap_shortens_episodes_and_travels_to_the_shipped_policy(
    tmp_path, monkeypatch
):
    """--eval-max-episode-steps caps a run's evaluation episodes (Seaquest's idle Q-networks ran
    every 27k-step episode to the limit); the cap is recorded, shipping re-measures with it, and
    a resume may change it."""
    from pldt_bench.zoo.evaluation import evaluate

    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path))
    with pytest.raises(BenchError, match="--eval-max-episode-steps must be >= 1"):
        _config(eval_max_episode_steps=0).validate()
    job = _trained(_config(total_steps=200, medium_score=1e9, eval_max_episode_steps=4))
    evals = job.state["evaluations"]
    assert [e["length_mean"] <= 4 for e in evals] == [True, True]
    snap = job.dir / f"{evals[-1]['snapshot']}.json"
    assert read_metadata(snap)["evaluation"]["max_episode_steps"] == 4
    uncapped = evaluate(load_policy(snap), TOY, episodes=10, first_seed=1_000_000)
    assert uncapped.length_mean > 4  # so the cap is what shortened the run's episodes
    shipped = read_metadata(ship(snap, "toy-capped", out_dir=tmp_path / "ship", half=False))
    assert shipped["evaluation"]["max_episode_steps"] == 4
    assert shipped["evaluation"]["length_mean"] <= 4
    again = Job(_config(total_steps=300, medium_score=1e9), zenv=TOY, log=lambda m: None)
    again.start(resume=True)  # the cap is an evaluation setting: a resume may drop it
    last = again.run()["evaluations"][-1]
    assert last["steps"] == 300 and last["length_mean"] > 4
    capped = _config(total_steps=400, medium_score=1e9, eval_max_episode_steps=4)
    third = Job(capped, zenv=TOY, log=lambda m: None)
    third.start(resume=True)
    third.run()
    # Stages come from snapshots at 100, 300 (evaluated uncapped) and 400: all are shipped
    # with the run's current cap.
    paths = ship_stages("toy", "toy-stage", stages=3, out_dir=tmp_path / "stages", half=False)
    metas = [read_metadata(p)["evaluation"] for p in paths]
    assert [m["max_episode_steps"] for m in metas] == [4, 4, 4]
    assert all(m["length_mean"] <= 4 for m in metas)
    assert [read_metadata(p)["provenance"]["total_steps"] for p in paths] == [100, 300, 400]
