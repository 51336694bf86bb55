"""What PLDT (and DT / GDT) tell the trainer: the extra datasets they need, the prompts drawn
from the one handed in, and the random generators to checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
from test_sequence_agents import make, toy_episodes

from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.gdt import GDT, GDTConfig
from pldt_bench.algos.pldt import PLDT, PLDTConfig
from pldt_bench.errors import BenchError
from pldt_bench.training.checkpoints import run_generators


def test_pldt_asks_for_its_prompt_dataset_only_when_it_uses_one() -> None:
    assert make(PLDT, PLDTConfig).datasets() == {}
    assert make(PLDT, PLDTConfig, prompt_dataset="hopper-expert-v0").datasets() == {
        "prompt": "hopper-expert-v0"
    }
    off = make(PLDT, PLDTConfig, prompt_dataset="hopper-expert-v0", use_prompt=False)
    assert off.datasets() == {}  # the no-prompt ablation needs no prompts


def test_prompts_come_from_the_dataset_handed_in() -> None:
    train, other = toy_episodes(seed=0), toy_episodes(seed=1)
    agent = make(PLDT, PLDTConfig, prompt_dataset="other-v0")
    sampler = agent.make_sampler(train, np.random.default_rng(0), extra={"prompt": other})
    prompt = agent.eval_prompts["default"].observations[0]  # (K′, obs) normalised by the task
    rows = {o.tobytes() for o in other.observations.astype(np.float32)}
    assert all(o.tobytes() in rows for o in prompt)  # TASK has no statistics: raw states
    assert not any(o.tobytes() in {t.tobytes() for t in train.observations} for o in prompt)
    batch = sampler.sample(4)
    assert batch.prompts is not None and batch.prompts.observations.shape[:2] == (4, 5)
    own = make(PLDT, PLDTConfig)  # no prompt_dataset: the training set's own trajectories
    own.make_sampler(train, np.random.default_rng(0), extra={"prompt": other})
    assert all(
        o.tobytes() in {t.tobytes() for t in train.observations}
        for o in own.eval_prompts["default"].observations[0]
    )


def test_a_prompt_dataset_not_handed_in_fails_naming_it() -> None:
    agent = make(PLDT, PLDTConfig, prompt_dataset="hopper-expert-v0")
    with pytest.raises(BenchError, match=r"'hopper-expert-v0'.*extra=\{'prompt'"):
        agent.make_sampler(toy_episodes(), np.random.default_rng(0))


def test_generators_are_the_samplers_rng_under_its_old_name() -> None:
    # The trainer's find_generators named the sampler's rng "['sampler'].segments.rng" (PLDT)
    # in checkpoints written before generators() existed; the same path keeps them resuming.
    rng = np.random.default_rng(0)
    agent = make(PLDT, PLDTConfig)
    sampler = agent.make_sampler(toy_episodes(), rng)
    assert agent.generators() == {}
    # One generator, listed under both samplers; the checkpoint keeps each object once.
    assert run_generators(agent, sampler, rng) == {"['sampler'].segments.rng": rng}
    no_prompt = make(PLDT, PLDTConfig, use_prompt=False)
    no_prompt_sampler = no_prompt.make_sampler(toy_episodes(), rng)
    assert run_generators(no_prompt, no_prompt_sampler, rng) == {"['sampler'].segments.rng": rng}
    assert sampler.prompts is not None
    sampler.prompts.rng = other = np.random.default_rng(1)  # a sampler given two generators
    assert run_generators(agent, sampler, rng) == {
        "['sampler'].segments.rng": rng,
        "['sampler'].prompts.rng": other,
    }
    for cls, cfg in ((DT, DTConfig), (GDT, GDTConfig)):
        assert make(cls, cfg).generators() == {}  # torch's global generator: the trainer's
