"""Training stages inside one program (omega.agents.train.Schedule) against the same stages as
separate programs, one per stage, each with its own config and env."""

import dataclasses

import jax
import numpy as np
import pytest

from omega.agents.testing import small_config
from omega.agents.toy_env import ToyHopEnv
from omega.agents.train import Schedule, make_trainer
from omega.agents.variants import VARIANTS
from omega.presets import customize, get_preset, program_schedule, stage_plan

CONFIG = small_config(num_envs=16, num_steps=8, iterations_per_chunk=2)
LATE = dataclasses.replace(CONFIG, ppo=dataclasses.replace(CONFIG.ppo, entropy_coef=0.002, max_lr=2e-3))
ENV, LATE_ENV = ToyHopEnv(action_penalty=0.01), ToyHopEnv(action_penalty=0.04)


@pytest.mark.slow  # compiles three toy training programs
def test_one_program_trains_as_the_stages_apart():
    key = jax.random.PRNGKey(3)
    early, late = make_trainer(CONFIG, ENV), make_trainer(LATE, LATE_ENV)
    schedule = Schedule(
        starts=(0, CONFIG.iterations_per_chunk),
        ppo=(("entropy_coef", (CONFIG.ppo.entropy_coef, 0.002)), ("max_lr", (CONFIG.ppo.max_lr, 2e-3))),
        reward=(("reward_action", (0.0, 0.04 / 0.01 - 1.0)),),  # the toy env's action term, weight x4
    )
    one = make_trainer(CONFIG, ENV, schedule=schedule)
    init = jax.jit(early.init)(key, VARIANTS["proposed"])

    apart, _ = jax.jit(early.train_chunk)(init)
    apart, m_late = jax.jit(late.train_chunk)(apart)
    chunk = jax.jit(one.train_chunk)
    together, m1 = chunk(init)
    together, m2 = chunk(together)

    np.testing.assert_array_equal(np.asarray(m1["schedule_stage"]), 0)
    np.testing.assert_array_equal(np.asarray(m2["schedule_stage"]), 1)
    np.testing.assert_allclose(np.asarray(m2["learning_rate"]), np.asarray(m_late["learning_rate"]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(apart.params), jax.tree.leaves(together.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-6)
    # the late stage's own learning (not a copy of the early one's)
    early_only, _ = jax.jit(early.train_chunk)(jax.jit(early.train_chunk)(init)[0])
    assert not np.allclose(
        np.asarray(early_only.params["actor"]["params"]["log_std"]),
        np.asarray(together.params["actor"]["params"]["log_std"]),
    )


def test_the_paper_stages_are_one_program():
    preset = customize(get_preset("paper"), chunks=4, iterations_per_chunk=5)
    plans = stage_plan(preset)
    s = program_schedule(plans)
    assert s is not None and s.starts == tuple(p.first_chunk * 5 for p in plans)
    ppo = dict(s.ppo)
    assert ppo["entropy_coef"][-1] == 0.003 and ppo["desired_kl"][-1] == 0.005
    reward = dict(s.reward)
    # stages at chunks 1 (off-schedule penalty), 2 (tracking) and 3 (smaller PPO steps) of 4
    assert [p.first_chunk for p in plans] == [0, 1, 2, 3]
    # off_schedule_contact -0.5 -> -2.0: its weighted contribution added 3 more times
    assert reward["off_schedule_contact"] == (0.0, 3.0, 3.0, 3.0)
    # tracking_lin_vel 2 -> 6: its weighted contribution added twice; tracking_mean_lin_vel 0 -> 6: the unit term x 6
    assert reward["tracking_lin_vel"] == (0.0, 0.0, 2.0, 2.0)
    assert reward["unit/tracking_mean_lin_vel"][-1] == 6.0


def test_stages_that_change_more_than_weights_and_coefficients_are_apart():
    preset = customize(get_preset("paper"), chunks=4, iterations_per_chunk=5)
    stages = preset.stages + (type(preset.stages[0])(0.6, env=("randomization.friction=(0.5,0.9)",)),)
    plans = stage_plan(dataclasses.replace(preset, stages=stages))
    assert program_schedule(plans) is None


@pytest.mark.parametrize(
    "bad, match",
    [
        (Schedule(starts=(1,)), "begin at 0"),
        (Schedule(starts=(0, 5), ppo=(("num_epochs", (1.0, 2.0)),)), "cannot change"),
        (Schedule(starts=(0, 5), reward=(("alive", (1.0,)),)), "coefficients"),
    ],
)
def test_bad_schedules_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        make_trainer(CONFIG, ENV, schedule=bad)
