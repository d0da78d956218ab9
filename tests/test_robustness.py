"""The closed-chain robustness suite (omega.studies.robustness, experiments.robustness): the robot
family reaches the stand-in (inertia clip by hand, IMU tilt, delay, gains), the gait measures
against analytic traces, the random draws stay in their ranges, and the quick grid through the
CLI writes its table, JSON and figure."""

import csv
import json
import math

import numpy as np
import pytest

from omega.physics import parallel_model as pm
from omega.physics import robot as rb
from omega.studies import robustness as rs

POLICY = "docs/policies/ablation_paper1300_recipe_gpu_proposed_5runs.npz"


def test_inertia_factors_keep_the_triangle_inequality():
    """Roll ×0.2 of (0.02, 0.02, 0.03): (0.004, 0.02, 0.03) breaks A + B ≥ C, so the yaw moment
    is clipped to 0.024; yaw ×2 gives 0.06, clipped to 0.04; pitch ×0.5 stays as scaled (on the bound)."""
    v = rs.check_values({"inertia_roll": 0.2})
    np.testing.assert_allclose(rs.base_inertia(v), [0.004, 0.02, 0.024], rtol=1e-8)
    np.testing.assert_allclose(rs.base_inertia(rs.check_values({"inertia_yaw": 2.0})), [0.02, 0.02, 0.04], rtol=1e-8)
    np.testing.assert_allclose(rs.base_inertia(rs.check_values({"inertia_pitch": 0.5})), [0.02, 0.01, 0.03], rtol=1e-8)
    with pytest.raises(ValueError, match="unknown robustness parameter"):
        rs.check_values({"inertia": 2.0})


def test_robot_values_reach_the_stand_in():
    """A robot of the family: its model holds the varied masses, CoM, armature, damping, friction
    and contact solref; the motor model the delay in ticks, the strength and the IMU tilt."""
    v = rs.check_values(
        dict(
            com_x=0.02,
            com_z=-0.03,
            base_mass=1.3,
            link_mass=0.7,
            hip_armature=4.0,
            joint_damping=0.25,
            friction=0.3,
            contact_timeconst=0.05,
            motor_delay_ms=10.0,
            motor_strength=0.8,
            imu_tilt_y=-3.0,
        )
    )
    m, ix = pm.build_parallel_model(pm.RECOMMENDED_TIMESTEP_S, physics=rs.physical_params(v))
    b = ix.base_body
    assert m.body_mass[b] == pytest.approx(1.3 * rb.BASE_MASS_KG)
    np.testing.assert_allclose(m.body_ipos[b], [0.02, 0.0, rb.BASE_COM_OFFSET_M[2] - 0.03], atol=1e-12)
    assert pm.total_mass(m) == pytest.approx(
        1.3 * rb.BASE_MASS_KG + 0.7 * (rb.TOTAL_MASS_KG - rb.BASE_MASS_KG), abs=1e-9
    )
    np.testing.assert_allclose(m.dof_armature[ix.motor_qvel], 4.0 * rb.ROLL_PITCH_ARMATURE)
    np.testing.assert_allclose(m.dof_damping[ix.motor_qvel], 0.25 * rb.JOINT_DAMPING)
    assert m.geom_friction[ix.foot_geom, 0] == pytest.approx(0.3) and m.geom_solref[ix.foot_geom, 0] == pytest.approx(
        0.05
    )
    mc = rs.motor_config(v, seed=3, pd_dt=0.002)
    assert mc.delay_ticks == 5 and mc.strength == 0.8
    np.testing.assert_allclose(mc.imu_mount_rpy_rad, [0.0, math.radians(-3.0), 0.0])


def test_random_draws_stay_in_their_ranges():
    draws = rs.random_draws(200, seed=5)
    assert draws == rs.random_draws(200, seed=5) and draws != rs.random_draws(200, seed=6)
    for name, p in rs.PARAMETERS.items():
        x = np.array([d[name] for d in draws])
        assert x.min() >= p.lo - 1e-12 and x.max() <= p.hi + 1e-12, name
        assert x.max() - x.min() > 0.5 * (p.hi - p.lo), name  # spread over the range
    delays = np.array([d["motor_delay_ms"] for d in draws])
    assert set(delays.tolist()) == {0.0, 2.0, 4.0, 6.0, 8.0, 10.0}


def test_gait_measures_on_analytic_traces():
    """50 Hz samples: v_x = 0.2 + A sin(2π t / T) against a 0.2 m/s command → speed error the
    mean of |A sin| over the 20 samples of a period, A·cot(π/20)/10 (Σ_k sin(πk/n) = cot(π/2n)),
    period speed error 0 (whole periods average the swing out); a
    foot on the ground for the first half of every 0.4 s period → hop period 0.4 s."""
    dt, T, A = 0.02, 0.4, 0.1
    t = np.arange(1, 1001) * dt
    v = np.stack([0.2 + A * np.sin(2 * np.pi * t / T), np.zeros_like(t)], 1)
    clearance = np.where((t % T) < T / 2 - 1e-9, 0.0, 0.05)
    g = rs.gait_measures(t, v, clearance, (0.2, 0.0), T, dt)
    assert g["speed_error"] == pytest.approx(A / math.tan(math.pi / 20) / 10, rel=1e-9)
    assert g["period_speed_error"] == pytest.approx(0.0, abs=1e-9)
    assert g["hop_period_s"] == pytest.approx(T, abs=1e-9) and g["touchdowns"] == 49
    g = rs.gait_measures(t[:1], v[:1], clearance[:1], (0.2, 0.0), T, dt)
    assert math.isnan(g["hop_period_s"])


def test_plan_covers_the_grid():
    grid = rs.DEFAULT_GRID
    eps = rs.plan_episodes(grid, 5)
    per = len(eps) // 5
    n_oat = len(grid.oat_grid()) * len(grid.oat_bases) * len(grid.oat_commands)
    n_nom = sum(len(grid.nominal_commands[b]) for b in grid.nominal_bases)
    assert per == n_nom + n_oat + sum(grid.draws.values())
    assert len(grid.oat_grid()) == 2 * len(rs.PARAMETERS)  # the two ends of every range
    draws = [e for e in eps if e.group == "draw" and e.base == "3d"]
    # the same robots for every policy, the commands in turn
    assert {e.values for e in draws if e.policy == 0} == {e.values for e in draws if e.policy == 4}
    assert len({(e.vx, e.period) for e in draws}) == len(rs.ALL_COMMANDS)
    assert len({e.seed for e in eps}) == len(eps)
    with pytest.raises(ValueError, match="base"):
        rs.SuiteGrid(oat_bases=("2d",)).validate()


@pytest.mark.slow
def test_quick_suite_through_the_cli(tmp_path, capsys):
    """``python -m experiments.robustness --quick`` on one proposed run of the final policies:
    every planned episode is reported, the nominal robot survives its 2 s and hops near T, the
    CSV, markdown, JSON and PNG are written and agree."""
    from experiments.robustness import main

    res = main(["--policy", POLICY, "--seeds", "0", "--quick", "--workers", "1", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "robustness:" in out and "warp" not in out
    eps = res["episodes"]
    assert len(eps) == len(rs.plan_episodes(rs.QUICK_GRID, 1))
    nominal = [e for e in eps if e["group"] == "nominal"]
    assert nominal and all(e["survived"] and e["survival_time_s"] == 2.0 for e in nominal)
    assert all(0.8 < e["hop_period_s"] / e["period"] < 1.2 for e in nominal)
    assert all(0.0 <= e["clamp_fraction"] <= 1.0 and e["peak_torque_nm"] <= 9.0 + 1e-9 for e in eps)
    with open(tmp_path / "robustness.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(res["summary"])
    for row, s in zip(rows, res["summary"]):
        n = [
            e
            for e in eps
            if e["group"] == s["group"]
            and e["parameter"] == s["parameter"]
            and e["base"] == s["base"]
            and (s["group"] != "oat" or e["value"] == s["value"])
        ]
        assert int(row["episodes"]) == len(n) and float(row["survival"]) == pytest.approx(
            np.mean([e["survived"] for e in n])
        )
    js = json.loads((tmp_path / "robustness.json").read_text())
    assert set(js["acceptance"]["pooled"]["pass"]) == {
        "survival",
        "speed_error",
        "hop_period",
        "nominal_speed_error",
        "clamp_fraction",
    }
    osc = js["draws_pd_loop_oscillation_rad"]
    assert {b: len(v) for b, v in osc.items()} == {b: len(v) for b, v in js["draws"].items()}
    pooled = js["acceptance"]["pooled"]
    settled = [e for e in eps if e["group"] == "draw" and e["base"] == "3d" and osc["3d"][e["draw"]] <= 0.005]
    if settled:
        assert pooled["survival_pd_settled"] == pytest.approx(np.mean([e["survived"] for e in settled]))
    assert (tmp_path / "robustness_survival.png").stat().st_size > 10_000
    assert "| nominal | 3d |" in (tmp_path / "robustness.md").read_text()


def test_the_pd_loop_alone_settles_up_to_8_ms_of_delay_and_not_at_10():
    """The paper's motor PD (Kp 20, Kd 0.5, 500 Hz) on the nominal stand-in, base welded, holding
    a constant target: the motor angles settle with a delay of 0, 4 or 8 ms and keep oscillating
    with 10 ms (a delayed PD's instability: the damping term acts a quarter period late), and
    sooner with a lighter rotor (hip armature ×0.25 at 8 ms)."""
    osc = {ms: rs.pd_loop_oscillation({"motor_delay_ms": ms}, 20.0, 0.5) for ms in (0.0, 4.0, 8.0, 10.0)}
    assert all(osc[ms] < rs.PD_LOOP_SETTLED_RAD for ms in (0.0, 4.0, 8.0)), osc
    assert osc[10.0] > 10 * rs.PD_LOOP_SETTLED_RAD, osc
    light = rs.pd_loop_oscillation({"motor_delay_ms": 8.0, "hip_armature": 0.25}, 20.0, 0.5)
    assert light > rs.PD_LOOP_SETTLED_RAD, light


def test_acceptance_reports_the_survival_on_the_draws_whose_pd_loop_settles():
    """Draws 1 and 3 of four marked unsettled: the survival on the others and the ceiling, by hand."""
    rows = [
        dict(rs_row, draw=d, survived=ok, survival_time_s=20.0 if ok else 1.0)
        for d, ok in ((0, True), (1, False), (2, False), (3, False), (0, True), (2, True))
        for rs_row in [_draw_row()]
    ]
    acc = rs.acceptance(rows, unsettled_draws=[1, 3])["pooled"]
    assert acc["survival"] == pytest.approx(3 / 6)
    assert acc["survival_pd_settled"] == pytest.approx(3 / 4)
    assert acc["survival_ceiling"] == pytest.approx(4 / 6)


def _draw_row() -> dict:
    """A 3D random-draw episode row with neutral measures."""
    return dict(
        policy=0,
        group="draw",
        parameter="",
        value=None,
        base="3d",
        vx=0.2,
        period=0.4,
        stop_reason=None,
        peak_torque_nm=5.0,
        clamp_fraction=0.0,
        max_closure_error_m=0.0,
        max_motor_speed_rad_s=1.0,
        cpu_time_s=1.0,
        speed_error=0.05,
        period_speed_error=0.04,
        hop_period_s=0.4,
        touchdowns=50,
    )


def test_cli_refuses_bad_settings(capsys):
    from experiments.robustness import main

    with pytest.raises(SystemExit):
        main(["--policy", POLICY, "--params", "inertia,friction"])
    assert "unknown parameter" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--policy", POLICY, "--values", "1"])
    assert "oat_values" in capsys.readouterr().err
