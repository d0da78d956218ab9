"""Model-based controllers (baselines) that run through the same environment physics as the policy."""

from omega.control.slip import (
    SlipConfig,
    SlipState,
    make_slip_step,
    raibert_foot_offset,
    slip_control,
    slip_init,
    slip_step,
    slip_substep,
    torques_from_foot_force,
)

__all__ = [
    "SlipConfig", "SlipState", "make_slip_step", "raibert_foot_offset", "slip_control", "slip_init",
    "slip_step", "slip_substep", "torques_from_foot_force",
]
