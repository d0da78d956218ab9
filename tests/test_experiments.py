"""Experiment helpers that compute reported numbers: checked on synthetic signals with known answers."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.perturbation import recovery_time, summarize_recoveries


def test_recovery_time_on_a_synthetic_push():
    dt, period, push = 0.02, 0.4, 5.7
    t = np.arange(1, 601) * dt  # 12 s
    rng = np.random.default_rng(0)
    speed_err = 0.02 + 0.005 * rng.standard_normal(t.size) ** 2
    sched_err = np.zeros(t.size)
    # the push disturbs speed and schedule for 1.6 s (4 periods), then everything is back to normal
    disturbed = (t > push) & (t <= push + 1.6)
    speed_err[disturbed] += 0.3
    sched_err[disturbed] = 0.5
    rec = recovery_time(t, speed_err, sched_err, period, push)
    # recovery is declared at the end of the first clean period after the disturbance
    # declared at the end of the first whole clean period: within two periods of the true end
    assert 1.6 + 1e-9 < rec <= 1.6 + 2 * period + 1e-9
    assert recovery_time(t, speed_err, sched_err, period, push, hold_s=None) == rec  # nothing else happens later
    # a fall (alive drops to 0 and stays) is never a recovery
    alive = (t < 6.5).astype(float)
    assert np.isnan(recovery_time(t, speed_err, sched_err, period, push, alive))
    assert np.isnan(recovery_time(t, speed_err, sched_err, period, push, alive, hold_s=None))
    # one excursion 4.3 s after the disturbance (the last period of the trace, no push there):
    # the 2 s hold window has ended before it, the strict definition never sees a clean tail
    late = speed_err.copy()
    late[t > 11.6] += 0.3
    assert recovery_time(t, late, sched_err, period, push) == rec
    assert np.isnan(recovery_time(t, late, sched_err, period, push, hold_s=None))
    # a hold window longer than what is left of the trace cannot be judged
    assert np.isnan(recovery_time(t, speed_err, sched_err, period, push, hold_s=5.0))
    assert recovery_time(t, speed_err, sched_err, period, push, hold_s=4.0) == rec  # ends with the trace


def test_recovery_with_the_speed_band_floored_at_the_tolerance():
    """A quiet gait (pre-push speed error 0.01 m/s, no spread) that, after the push, settles at
    0.03 m/s for good: outside its own band forever, inside the 0.05 m/s tolerance from the end
    of the disturbance on; a settled error above the tolerance is outside both."""
    from experiments.perturbation import SPEED_TOLERANCE_M_S

    dt, period, push = 0.02, 0.4, 5.7
    t = np.arange(1, 1001) * dt  # 20 s
    sched = np.zeros(t.size)
    err = np.full(t.size, 0.01)
    err[t > push] = 0.03
    err[(t > push) & (t <= push + 1.2)] = 0.3  # 3 periods disturbed
    assert np.isnan(recovery_time(t, err, sched, period, push))  # 0.03 > its own band (0.011)
    rec = recovery_time(t, err, sched, period, push, min_speed_band=SPEED_TOLERANCE_M_S)
    assert 1.2 < rec <= 1.2 + 2 * period + 1e-9  # the end of the first whole clean period
    high = np.where(t > push + 1.2, SPEED_TOLERANCE_M_S + 0.01, err)
    assert np.isnan(recovery_time(t, high, sched, period, push, min_speed_band=SPEED_TOLERANCE_M_S))


def test_recovery_summary_over_trials():
    """Median with never-recovered trials ranked last, and the fractions, on hand-counted cases."""
    nan = float("nan")
    s = summarize_recoveries([0.7, 3.1, nan, 1.5, 2.0], target_s=2.0)
    assert s["median_s"] == 2.0  # sorted: 0.7, 1.5, 2.0, 3.1, inf
    assert s["recovered_fraction"] == 0.8 and s["within_target_fraction"] == 0.6
    # half or more never recover: no finite median (not the median of the ones that did)
    assert np.isnan(summarize_recoveries([0.5, nan, nan, 1.0])["median_s"])
    assert summarize_recoveries([0.5, nan, 1.0])["median_s"] == 1.0


def test_plot_training_reads_a_sweep(tmp_path):
    """plot_training groups a sweep's rows by run, keeps iteration order, turns nulls into NaN,
    colours runs by variant in experiments.ablation's run order, and writes the figure."""
    import json

    import numpy as np

    from experiments import plot_training as pt

    rows = [
        {"chunk": 0, "run": r, "iteration": i, "episode_return": None if (r, i) == (1, 2) else 10 * r + i}
        for i in (1, 2, 3)
        for r in range(6)
    ]
    f = tmp_path / "train" / "metrics.jsonl"
    f.parent.mkdir()
    f.write_text("\n".join(json.dumps(x) for x in rows) + "\n")
    assert pt.find_metrics(tmp_path) == f
    runs = pt.load_rows(f)
    assert sorted(runs) == list(range(6))
    np.testing.assert_array_equal(runs[4]["iteration"], [1, 2, 3])
    np.testing.assert_array_equal(runs[4]["episode_return"], [41, 42, 43])
    assert np.isnan(runs[1]["episode_return"][1])
    names, colours = pt.run_labels(6, 2)
    assert names == ["proposed", "proposed", "estimation_only", "estimation_only", "latent_only", "latent_only"]
    assert pt.run_labels(6, None)[1] is None
    out = pt.plot(runs, tmp_path / "c.png", 2, "t")
    assert out.stat().st_size > 10_000


def test_env_from_stages_are_parsed_and_checked():
    import pytest

    from experiments.common import env_from_stages
    from omega.presets import Stage

    got = env_from_stages(
        ["27:rewards.weights.tracking_lin_vel=6.0", "5:rewards.tracking_sigma=0.2", "27:rewards.weights.alive=1.0"],
        num_chunks=40,
    )
    assert got == (
        Stage(5 / 40, env=("rewards.tracking_sigma=0.2",)),
        Stage(27 / 40, env=("rewards.weights.tracking_lin_vel=6.0", "rewards.weights.alive=1.0")),
    )
    for bad in (
        "rewards.weights.alive=1.0",
        "x:rewards.weights.alive=1.0",
        "3:alive",
        "0:rewards.weights.alive=1.0",
        "40:rewards.weights.alive=1.0",
    ):
        with pytest.raises(SystemExit, match="--env-from"):
            env_from_stages([bad], num_chunks=40)


def test_dr_sensitivity_rejects_an_unknown_item():
    """--items names settings of item_configs; a typo is a clear error before any evaluation."""
    from experiments import dr_sensitivity

    with pytest.raises(SystemExit, match="unknown --items .*fricton"):
        dr_sensitivity.main(
            ["--policy", "docs/policies/ablation_paper1300_recipe_gpu_proposed_5runs.npz", "--items", "all,fricton"]
        )


def test_dr_sensitivity_checks_its_options_before_loading():
    """The outer-loop and --env options are checked as in experiments.ablation: a reference without
    the loop, a malformed loop spec, an unknown setting or one the items set is a clear error before
    the policy is loaded (the path does not exist)."""
    from experiments import dr_sensitivity

    with pytest.raises(SystemExit, match="--integrator-reference true needs --command-integrator"):
        dr_sensitivity.main(["--policy", "no/such/file.npz", "--integrator-reference", "true"])
    with pytest.raises(SystemExit, match="--command-integrator '1.0,x'"):
        dr_sensitivity.main(["--policy", "no/such/file.npz", "--command-integrator", "1.0,x"])
    with pytest.raises(SystemExit, match="no field 'rpy' in NoiseConfig"):
        dr_sensitivity.main(["--policy", "no/such/file.npz", "--env", "noise.rpy=0"])
    with pytest.raises(SystemExit, match="randomization.* is set per item"):
        dr_sensitivity.main(["--policy", "no/such/file.npz", "--env", "randomization.friction=(1.0,1.0)"])
    with pytest.raises(SystemExit, match="log-uniform"):
        dr_sensitivity.main(["--policy", "no/such/file.npz", "--log-uniform", "base_inertia_scale,friction_typo"])


def test_dr_sensitivity_items_and_offsets():
    """Each single-item config differs from the nominal one in exactly that field, set to the
    training range; the offsets are the alive-step means after the settling steps (by hand)."""

    import numpy as np

    from experiments.dr_sensitivity import item_configs, offsets
    from omega.physics.config import RandomizationConfig

    full, nominal = RandomizationConfig(), RandomizationConfig.off()
    got = item_configs(full, nominal)
    assert got["none"] == nominal and got["all"] == full
    fields = list(RandomizationConfig().ranges())
    assert set(got) - {"none", "all"} == {f for f in fields if getattr(full, f) != getattr(nominal, f)}
    for name, cfg in got.items():
        if name in ("none", "all"):
            continue
        differ = [f for f in fields if getattr(cfg, f) != getattr(nominal, f)]
        assert differ == [name] and getattr(cfg, name) == getattr(full, name)
    loo = item_configs(full, nominal, leave_one_out=True)
    for name in set(got) - {"none", "all"}:
        differ = [f for f in fields if getattr(loo[f"all but {name}"], f) != getattr(full, f)]
        assert differ == [name] and getattr(loo[f"all but {name}"], name) == getattr(nominal, name)
    assert len(loo) == 2 * len(got) - 2
    v = np.zeros((2, 5, 3))
    v[0, :, 0] = [9.0, 9.0, 0.4, 0.5, 0.6]  # episode 0: v_x after 2 settling steps 0.4, 0.5, 0.6
    v[1, :, 1] = [9.0, 9.0, 0.1, 0.3, 7.0]  # episode 1: v_y 0.1, 0.3, then dead (7.0 left out)
    alive = np.array([[1, 1, 1, 1, 1], [1, 1, 1, 1, 0]])
    off = offsets(v, alive, np.array([0.3, 0.0]), settle_steps=2)
    np.testing.assert_allclose(off["vx_offset"], [0.5 - 0.3, 0.0 - 0.3])
    np.testing.assert_allclose(off["vy_offset"], [0.0, 0.2])


def test_dr_sensitivity_ranges_from_the_policy_file():
    """``--ranges policy`` takes the randomization recorded in the policy file (here one trained
    before RandomizationConfig was widened), ``default`` the current RandomizationConfig()."""
    from experiments.dr_sensitivity import item_configs, item_ranges
    from omega.api import read_policy_meta
    from omega.physics.config import EnvConfig, RandomizationConfig
    from omega.serialize import config_from_dict

    path = "docs/policies/ablation_paper1300_recipe_gpu_proposed_5runs.npz"
    env = config_from_dict(EnvConfig, read_policy_meta(path)["env"], "env")
    assert item_ranges("default", env, path) == RandomizationConfig()
    own = item_ranges("policy", env, path)
    assert own == env.randomization and own != RandomizationConfig()
    assert item_configs(own, RandomizationConfig.off())["all"] == own
    with pytest.raises(SystemExit, match="records no environment configuration"):
        item_ranges("policy", None, path)


def test_train_option_sets_the_train_config_and_rejects_bad_settings():
    """``--train NAME=VALUE`` reaches the TrainConfig that the ablation trains with (after the
    preset and --envs); an unknown field or a value the config rejects is a clear exit."""
    import pytest

    from experiments.ablation import build_parser
    from experiments.common import preset_from_args

    p = build_parser()
    cfg = preset_from_args(
        p.parse_args(["--envs", "32", "--train", "reset_mode=per_rollout", "--train", "ppo.num_epochs=2"])
    ).train
    assert (cfg.num_envs, cfg.reset_mode, cfg.ppo.num_epochs) == (32, "per_rollout", 2)
    assert preset_from_args(p.parse_args([])).train.reset_mode == "per_step"
    for bad, msg in (("reset_mode=never", "reset_mode must be one of"), ("ppo.num_epoks=2", "num_epoks")):
        with pytest.raises(SystemExit, match=f"invalid settings: .*{msg}"):
            preset_from_args(p.parse_args(["--train", bad]))


def test_init_from_continues_at_the_chunk_the_policy_reached():
    """--init-from a policy saved at iteration 400 of the paper preset (16 chunks of 50) trains
    chunks 9..16, not 16 more chunks; a count that is not whole chunks, runs saved at different
    iterations and a count past the budget are refused."""
    from omega.studies.ablation import StudyError, chunks_trained

    assert chunks_trained(np.array([400, 400, 400]), 50, 16) == 8
    assert chunks_trained(np.array([0]), 50, 16) == 0
    assert chunks_trained(np.array([800]), 50, 16) == 16
    with pytest.raises(StudyError, match="whole number of chunks"):
        chunks_trained(np.array([420]), 50, 16)
    with pytest.raises(StudyError, match="different iterations"):
        chunks_trained(np.array([400, 450]), 50, 16)
    with pytest.raises(StudyError, match="past the budget"):
        chunks_trained(np.array([900]), 50, 16)


def test_init_from_holds_the_learning_rate_for_one_iteration():
    """--init-from starts fresh optimisers, so the ablation sets ppo.lr_warmup_steps to one
    iteration's optimiser steps and restarts the adaptive rate at min_lr; a --train setting of
    the steps wins; a bad value is refused at the boundary."""
    from experiments.common import with_train_settings
    from omega.agents.config import PPOConfig, TrainConfig
    from omega.studies.ablation import init_from_warmup

    cfg = TrainConfig(ppo=PPOConfig(num_epochs=5, num_minibatches=4))
    assert init_from_warmup(cfg).ppo.lr_warmup_steps == 20
    own = with_train_settings(cfg, ["ppo.lr_warmup_steps=3"], "--train")
    assert init_from_warmup(own).ppo.lr_warmup_steps == 3
    with pytest.raises(SystemExit, match="lr_warmup_steps"):
        with_train_settings(cfg, ["ppo.lr_warmup_steps=-1"], "--train")

    # ...and the rate restarts at min_lr (adaptive schedule), whatever the file saved; a fixed one is kept
    import dataclasses

    import flax

    from omega.studies.ablation import fresh_optimiser_rate

    @flax.struct.dataclass
    class S:
        learning_rate: jnp.ndarray

    saved = S(learning_rate=jnp.asarray([5.8e-4, 2.6e-4], jnp.float32))
    np.testing.assert_allclose(
        np.asarray(fresh_optimiser_rate(saved, cfg.ppo).learning_rate), [cfg.ppo.min_lr] * 2, rtol=1e-6
    )
    assert fresh_optimiser_rate(saved, cfg.ppo).learning_rate.dtype == jnp.float32
    fixed = dataclasses.replace(cfg.ppo, lr_schedule="fixed")
    np.testing.assert_array_equal(
        np.asarray(fresh_optimiser_rate(saved, fixed).learning_rate), np.asarray(saved.learning_rate)
    )


@pytest.mark.parametrize(
    "setting, saved_msg, stage_msg",
    [
        # critic_vel_mean makes the critic's input 2 entries longer
        ("critic_vel_mean=False", "privileged state of 28 entries, this env's has 26", "size the networks' inputs"),
        # a longer history_len makes the encoder's input 3 frames longer
        ("history_len=8", "encoder reads a history of 5 steps, this env's is 8", "size the networks' inputs"),
    ],
)
@pytest.mark.slow
def test_a_network_input_of_another_size_is_refused(tmp_path, monkeypatch, setting, saved_msg, stage_msg):
    """Continuing a saved policy (critic of 28 entries, encoder of 5 steps) in an env whose
    network inputs differ, without --widen-critic / --widen-history, or changing the setting in a
    later stage, stops with a clear message before anything is compiled (not a shape error inside
    the jitted step, nor after the sweep's initial state is built)."""
    import omega.studies.ablation as ablation
    from experiments.ablation import main

    def no_init(*_):
        raise AssertionError("the sweep's initial state was built before the refusal")

    monkeypatch.setattr(ablation, "init_sweep", no_init)

    policy = "docs/policies/ablation_paper1300_recipe_gpu_proposed_5runs.npz"
    small = ["--preset", "paper", "--variants", "proposed", "--seeds", "1", "--envs", "4"]
    with pytest.raises(SystemExit, match=saved_msg):
        main(small + ["--out", str(tmp_path / "a"), "--init-from", policy, "--env", setting])
    with pytest.raises(SystemExit, match=stage_msg):
        main(small + ["--out", str(tmp_path / "b"), "--env-from", f"3:{setting}"])


def _continued_from_docs_policy(setting: str, **widen):
    """(env, trainer, one run's continued state, load_policy's info of the saved run) for a docs
    policy continued with ``--env setting`` and the ``widen_*`` flag(s) of saved_policies."""
    from omega.agents.train import make_trainer
    from omega.api import load_policy
    from omega.physics.env import HopperEnv
    from omega.presets import customize, get_preset
    from omega.studies.ablation import saved_policies, with_saved_policies
    from omega.studies.common import init_sweep

    policy = Path("docs/policies/joint_target_gpu.npz")
    preset = customize(get_preset("paper"), envs=4, env=["critic_vel_mean=False", setting])
    env = HopperEnv(preset.env)
    trainer = make_trainer(preset.train, env)
    runs = [("proposed", 0)]
    got = saved_policies(policy, runs, preset, env.observation_size, env.privileged_size, env.history_len, **widen)
    state = with_saved_policies(init_sweep(trainer, runs), got)
    _, saved = load_policy(str(policy), ("proposed", 0))
    return env, trainer, jax.tree.map(lambda a: a[0], state), saved


@pytest.mark.slow
def test_widen_critic_continues_a_saved_critic_with_the_mean_velocity():
    """--widen-critic: the saved 26-entry critic of a docs policy, continued in an env with
    critic_vel_mean, gives the saved critic's values (through load_policy's own networks) for any
    v̄; the actor is the saved one."""
    from omega.agents.normalization import normalize_leaf

    env, trainer, one, saved = _continued_from_docs_policy("critic_vel_mean=True", widen_critic=True)
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(0.0, 1.0, (8, env.observation_size + 26)), jnp.float32)
    v_bar = jnp.asarray(rng.uniform(-0.4, 0.4, (8, 2)), jnp.float32)
    old = saved["networks"].critic.apply(
        saved["params"]["critic"], normalize_leaf(saved["obs_stats"], "privileged_state", x, None)
    )
    new = trainer.networks.critic.apply(
        one.params["critic"], normalize_leaf(one.obs_stats, "privileged_state", jnp.concatenate([x, v_bar], 1), None)
    )
    np.testing.assert_allclose(np.asarray(new), np.asarray(old), rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(
        np.asarray(one.params["actor"]["params"]["mean"]["kernel"]),
        np.asarray(saved["params"]["actor"]["params"]["mean"]["kernel"]),
    )


@pytest.mark.slow
def test_widen_history_continues_a_saved_encoder_with_a_longer_window():
    """--widen-history: the saved 5-step policy of a docs file, continued with history_len=8,
    gives the saved policy's action, velocity and contact estimates (load_policy's own networks
    on the newest 5 frames) for any content of the 3 older frames."""
    from omega.evaluation import make_policy

    env, trainer, one, saved = _continued_from_docs_policy("history_len=8", widen_history=True)
    rng = np.random.default_rng(4)
    O = env.observation_size
    hist = jnp.asarray(rng.normal(0.0, 1.0, (6, 8, O)), jnp.float32)
    old = saved["policy"](
        saved["params"], saved["obs_stats"], saved["variant"], {"state": hist[:, -1], "history": hist[:, -5:]}
    )
    pol = make_policy(trainer.networks, trainer.config.normalize_observations, trainer.config.obs_clip)
    new = pol(one.params, one.obs_stats, one.variant, {"state": hist[:, -1], "history": hist})
    for a, b in zip(old, new):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)


def test_nominal_eval_robot_draws_the_modelled_robot_every_episode():
    """eval_env(robot="nominal"): every episode's parameters are those of the MJCF model and the
    config (masses, CoM, friction 0.8, gains, no latency, no noise), whatever the key and even
    where --env widened a range; the randomized robot draws them from the (overridden) ranges."""
    from omega.physics.config import EnvConfig
    from omega.studies.common import eval_env

    wide = ["randomization.com_offset_m=(-0.03,0.03)"]
    nom = eval_env(EnvConfig(), 6.0, overrides=wide, robot="nominal")
    rnd = eval_env(EnvConfig(), 6.0, overrides=wide)
    assert rnd.config.randomization.com_offset_m == (-0.03, 0.03)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    body_mass, body_ipos = np.asarray(nom.mj_model.body_mass), np.asarray(nom.mj_model.body_ipos)  # the MJCF's
    kp, kd = EnvConfig().kp, EnvConfig().kd
    for k in keys:
        p = nom._sample_params(k)
        np.testing.assert_allclose(np.asarray(p.body_mass), body_mass, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(p.body_ipos), body_ipos, atol=1e-7)
        np.testing.assert_allclose(np.asarray(p.kp), [kp] * 3, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(p.kd), [kd] * 3, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(p.motor_strength), [1.0] * 3)
        assert int(p.latency) == 0 and float(p.noise_scale) == 0.0
        assert abs(float(p.friction_value) - 0.8) < 1e-6
    base = rnd.index.base_body
    com = np.stack([np.asarray(rnd._sample_params(k).body_ipos[base]) - body_ipos[base] for k in keys])
    assert np.abs(com).max() > 0.01  # beyond the default ±1 cm: the override reached the randomized robot
    assert np.abs(com).max() <= 0.03 + 1e-6
    with pytest.raises(ValueError, match="robot 'real'"):
        eval_env(EnvConfig(), 6.0, robot="real")


def test_ablation_tables_from_synthetic_results():
    """tabulate: ID/OOD means over each seed's cells, then mean ± std across seeds, the ranking
    by ID speed error, and one CSV row per (variant, cell), on arrays with known answers."""
    from omega.physics.config import EnvConfig
    from omega.studies.ablation import METRICS, tabulate

    cfg = EnvConfig()
    speeds = [cfg.cmd_vx_range[0] - 0.2, 0.0, cfg.cmd_vx_range[1]]  # the first speed is OOD
    periods = [cfg.period_range[0], cfg.period_range[1] + 0.1]  # the second period is OOD
    runs = [("proposed", 0), ("proposed", 1), ("latent_only", 0), ("latent_only", 1)]
    shape = (len(runs), len(periods), len(speeds), 3)  # 3 episodes
    res = {k: np.zeros(shape) for k in METRICS}
    # speed error: the value is (run index + 1) in ID cells, 10 x that in OOD cells
    idm = np.zeros((len(periods), len(speeds)), bool)
    idm[0, 1:] = True
    for r in range(len(runs)):
        res["speed_error"][r] = np.where(idm[..., None], r + 1.0, 10.0 * (r + 1.0))
    res["survived"][:] = 1.0
    res["survived"][1, 0, 2, 0] = 0.0  # one fall in an ID cell of run 1: that cell's mean is 2/3
    rows, per_variant, summary, ranking = tabulate(res, runs, ["proposed", "latent_only"], speeds, periods, cfg)
    assert ranking == ["proposed", "latent_only"]
    s = summary["proposed"]["id"]["speed_error"]
    assert s["per_seed"] == [1.0, 2.0] and s["mean"] == 1.5 and abs(s["std"] - 0.5) < 1e-12
    assert summary["latent_only"]["ood"]["speed_error"]["mean"] == 35.0
    sv = summary["proposed"]["id"]["survived"]
    np.testing.assert_allclose(sv["per_seed"], [1.0, (1.0 + 2.0 / 3.0) / 2.0])
    assert len(rows) == 2 * len(periods) * len(speeds)
    cell = [x for x in rows if x["variant"] == "proposed" and x["period"] == periods[0] and x["speed"] == speeds[2]][0]
    assert cell["in_distribution"] and abs(cell["survived_mean"] - 5.0 / 6.0) < 1e-12
    assert abs(cell["survived_std_seeds"] - 1.0 / 6.0) < 1e-12
    assert not [x for x in rows if x["speed"] == speeds[0]][0]["in_distribution"]
    np.testing.assert_allclose(per_variant["latent_only"]["speed_error"], np.where(idm, 3.5, 35.0))


def test_error_split_of_a_swinging_velocity():
    """error_split on v_x = v_cmd + offset + A·sin(2πk/N): the period-mean error is |offset|, the
    within-period error the closed-form mean of |A·sin| over N samples (2A·cot(π/N)/N for even N);
    with no offset the per-step error equals it; windows with a fall are left out."""
    from experiments.dr_sensitivity import error_split

    n, periods, amp, settle = 20, 6, 0.1, 4
    k = np.arange(settle + n * periods)
    swing = amp * np.sin(2 * np.pi * (k - settle) / n)
    cmd = np.array([0.3, 0.0])
    v = np.zeros((2, k.size, 3))
    v[0, :, 0] = cmd[0] + 0.04 + swing
    v[1, :, 0] = cmd[0] + swing
    v[:, :settle, :] = 5.0  # the settling steps are left out
    alive = np.ones((2, k.size))
    v[1, -n:, 1] = 9.0
    alive[1, -3:] = 0.0  # episode 1 falls in its last window: that window is left out
    within = 2 * amp / np.tan(np.pi / n) / n
    s0 = error_split(v[:1], alive[:1], cmd, n, settle)
    assert abs(s0["period_mean"] - 0.04) < 1e-12 and abs(s0["within_period"] - within) < 1e-12
    assert s0["step"] > max(s0["period_mean"], s0["within_period"])
    s1 = error_split(v[1:], alive[1:], cmd, n, settle)
    assert abs(s1["period_mean"]) < 1e-12 and abs(s1["within_period"] - within) < 1e-12
    assert abs(s1["step"] - within) < 1e-12
    both = error_split(v, alive, cmd, n, settle)  # 6 + 5 windows
    assert abs(both["period_mean"] - 0.04 * 6 / 11) < 1e-12
    assert np.isnan(error_split(v[1:], np.zeros((1, k.size)), cmd, n, settle)["step"])
