"""The difficulty curriculum (omega.agents.config.CurriculumConfig): HopperEnv's randomization
level against envs built with the scaled ranges, and the trainer's gate against the survival
rates it logged."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega.agents.config import CURRICULUM_INFO_KEY, CurriculumConfig
from omega.agents.testing import small_config
from omega.agents.toy_env import ToyHopEnv, ToyState
from omega.agents.train import make_trainer
from omega.agents.variants import VARIANTS
from omega.physics.config import EnvConfig, RandomizationConfig
from omega.physics.env import EPISODE_MODEL_FIELDS, HopperEnv

RANDOMIZED = EPISODE_MODEL_FIELDS + ("kp", "kd")


@dataclasses.dataclass(frozen=True)
class LevelToyEnv(ToyHopEnv):
    """The toy env with a difficulty level: commands drawn from ``level`` × its range."""

    def reset(self, key, level=1.0) -> ToyState:
        s = super().reset(key)
        level = jnp.asarray(level, jnp.float32)
        return s.replace(command=level * s.command, info={**s.info, CURRICULUM_INFO_KEY: level})

    def step_no_reset(self, state, action):
        s = super().step_no_reset(state, action)
        return s.replace(info={**s.info, CURRICULUM_INFO_KEY: state.info[CURRICULUM_INFO_KEY]})

    def step(self, state, action):
        k_reset = jax.random.split(state.rng, 3)[1]
        nxt = self.step_no_reset(state, action)
        return self.auto_reset(nxt, self.reset(k_reset, state.info[CURRICULUM_INFO_KEY]))


def _scaled(rz: RandomizationConfig, level: float) -> RandomizationConfig:
    """Every range of ``rz`` scaled toward the modelled robot (off()) by ``level``, by hand."""
    off = RandomizationConfig.off()
    out = {}
    for name, (lo, hi) in rz.ranges().items():
        o = getattr(off, name)[0]
        if name in rz.log_uniform:  # scaled in log space: the level's range of the factor's logarithm
            out[name] = tuple(float(np.exp(np.log(o) + level * (np.log(x) - np.log(o)))) for x in (lo, hi))
        else:
            out[name] = (o + level * (lo - o), o + level * (hi - o))
    for name in ("latency_substeps", "torque_delay_substeps"):
        out[name] = tuple(int(np.floor(x + 0.5)) for x in out[name])
    return RandomizationConfig(**out, log_uniform=rz.log_uniform)


@pytest.fixture(scope="module")
def hopper():
    return HopperEnv(EnvConfig(planar=True))


def test_a_level_scales_log_uniform_ranges_in_log_space():
    """With ranges drawn log-uniformly, level 0.5 draws what an env with those ranges scaled in
    log space toward the modelled robot draws (the same keys)."""
    rz = RandomizationConfig(log_uniform=("base_inertia_scale", "armature_scale", "contact_timeconst_s"))
    env = HopperEnv(EnvConfig(planar=True, randomization=rz))
    scaled = HopperEnv(EnvConfig(planar=True, randomization=_scaled(rz, 0.5)))
    assert scaled.config.randomization.armature_scale == pytest.approx((0.5, 2.0))
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    a = jax.jit(jax.vmap(lambda k: env._sample_params(k, 0.5)))(keys)  # what reset(k, 0.5) draws
    b = jax.jit(jax.vmap(lambda k: scaled._sample_params(k, 1.0)))(keys)
    for name in RANDOMIZED:
        np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("level", [0.0, 0.5])
def test_a_level_draws_what_the_scaled_ranges_draw(hopper, level):
    """reset(key, level) gives the episode parameters of an env configured with the scaled ranges
    (same key, so the same uniform draws); level 0 is the modelled robot."""
    scaled = HopperEnv(dataclasses.replace(hopper.config, randomization=_scaled(hopper.config.randomization, level)))
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    a = jax.jit(jax.vmap(lambda k: hopper._sample_params(k, level)))(keys)  # what reset(k, level) draws
    b = jax.jit(jax.vmap(lambda k: scaled._sample_params(k, 1.0)))(keys)
    for name in RANDOMIZED + ("latency", "torque_delay", "noise_scale", "friction_value", "mass_scale"):
        np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), rtol=1e-5, atol=1e-7)
    if level == 0.0:
        off = HopperEnv(dataclasses.replace(hopper.config, randomization=RandomizationConfig.off()))
        nominal = jax.jit(jax.vmap(lambda k: off._sample_params(k, 1.0)))(keys)
        for name in RANDOMIZED:
            np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(nominal, name)), rtol=1e-6)
        assert float(jnp.max(a.noise_scale)) == 0.0 and int(jnp.max(a.latency)) == 0
        assert int(jnp.max(a.torque_delay)) == 0


def test_the_automatic_reset_restarts_at_the_episodes_level(hopper):
    """An episode that times out restarts at the level in its info (0: the modelled robot), not at
    the config's full ranges."""
    s = hopper.reset(jax.random.PRNGKey(1), 0.0)
    s = s.replace(step_count=jnp.int32(hopper.config.episode_steps - 1))
    nxt = jax.jit(hopper.step)(s, jnp.zeros(3))
    assert float(nxt.done) == 1.0 and float(nxt.info[CURRICULUM_INFO_KEY]) == 0.0
    off = HopperEnv(dataclasses.replace(hopper.config, randomization=RandomizationConfig.off()))
    nominal = off.reset(jax.random.PRNGKey(2)).params
    for name in RANDOMIZED:
        np.testing.assert_allclose(np.asarray(getattr(nxt.params, name)), np.asarray(getattr(nominal, name)), rtol=1e-6)


@pytest.mark.parametrize("survival", [0.0, 1.0])
def test_the_level_rises_where_the_run_survived(survival):
    """The logged level follows the gate recomputed from the logged survival rates; with a gate
    of 1.0 (every ended episode a timeout, never the case here) it stays at the start."""
    cur = CurriculumConfig(start=0.2, survival=survival, step=0.15)
    config = dataclasses.replace(small_config(num_envs=16, num_steps=8, iterations_per_chunk=6), curriculum=cur)
    trainer = make_trainer(config, LevelToyEnv(max_error=0.2))
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), VARIANTS["proposed"])
    np.testing.assert_allclose(np.asarray(state.env_state.info[CURRICULUM_INFO_KEY]), 0.2)
    assert float(jnp.max(jnp.abs(state.env_state.command))) <= 0.2 * LevelToyEnv().command_range + 1e-6
    state, m = jax.jit(trainer.train_chunk)(state)
    level, expected = np.asarray(m["curriculum_level"]), [0.2]
    for n_done, surv in zip(np.asarray(m["episodes_finished"]), np.asarray(m["survival_rate"])):
        up = n_done > 0 and surv >= survival
        expected.append(min(expected[-1] + 0.15, 1.0) if up else expected[-1])
    np.testing.assert_allclose(level, expected[:-1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.env_state.info[CURRICULUM_INFO_KEY]), expected[-1], rtol=1e-6)
    if survival == 0.0:
        assert expected[-1] > 0.2
    else:
        assert expected[-1] == 0.2


def test_a_curriculum_needs_an_env_with_a_level():
    config = dataclasses.replace(small_config(), curriculum=CurriculumConfig(start=0.0, step=0.1))
    with pytest.raises(ValueError, match="curriculum"):
        make_trainer(config, ToyHopEnv())
    with pytest.raises(ValueError, match="curriculum.survival"):
        dataclasses.replace(config, curriculum=CurriculumConfig(survival=1.5, step=0.1)).validate()


def test_a_file_from_before_the_contact_softness_item_reads_as_trained():
    """A recorded randomization without ``contact_timeconst_s`` (written before the item existed)
    reads back with MuJoCo's default contact (0.02 s, the item off), not the new training range;
    the other missing fields take their defaults."""
    from omega.serialize import config_from_dict, config_to_dict

    old = config_to_dict(RandomizationConfig())
    del old["contact_timeconst_s"], old["friction"]
    back = config_from_dict(RandomizationConfig, old)
    assert back.contact_timeconst_s == (0.02, 0.02)
    assert back.friction == RandomizationConfig().friction
    assert config_from_dict(RandomizationConfig, config_to_dict(RandomizationConfig())) == RandomizationConfig()
