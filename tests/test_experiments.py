"""Experiment helpers that compute reported numbers: checked on synthetic signals with known answers."""

import numpy as np

from experiments.perturbation import recovery_time


def test_recovery_time_on_a_synthetic_push():
    dt, period, push = 0.02, 0.4, 5.7
    t = np.arange(1, 501) * dt  # 10 s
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
    # a fall (alive drops to 0 and stays) is never a recovery
    alive = (t < 6.5).astype(float)
    assert np.isnan(recovery_time(t, speed_err, sched_err, period, push, alive))
