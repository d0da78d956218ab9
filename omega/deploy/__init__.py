"""Deployment: the robot-side control loop (policy 50 Hz, motor PD 500 Hz, safety), its backends
(the closed-chain MuJoCo stand-in with a motor/sensor model) and the checkpoint → policy adapter.

    from omega.deploy import DeploymentLoop, LoopConfig, StandInBackend, load_checkpoint_policy
    policy = load_checkpoint_policy("runs/ablation")          # obs_dict -> raw action
    backend = StandInBackend(planar=True)                     # or a real robot's backend
    log = DeploymentLoop(policy, backend, LoopConfig(), command=(0.2, 0.0), period=0.38).run(10.0, truth=backend.truth)
"""

from omega.deploy.loop import (
    Backend,
    CheckpointPolicy,
    DeploymentLoop,
    JointTargetActions,
    LoopConfig,
    ObservationBuilder,
    Safety,
    Sensors,
    StandInBackend,
    TorqueMappingActions,
    gait_phase,
    load_checkpoint_policy,
    quat_to_rpy,
    rpy_to_quat,
    tilt_angle,
)
from omega.deploy.motor_model import (
    DelayLine,
    MotorModel,
    MotorModelConfig,
    clamp_to_envelope,
    encoder_lsb_rad,
    envelope_limit,
    quantize_angle,
)

__all__ = [
    "Backend", "CheckpointPolicy", "DeploymentLoop", "JointTargetActions", "LoopConfig", "ObservationBuilder",
    "Safety", "Sensors", "StandInBackend", "TorqueMappingActions", "gait_phase", "load_checkpoint_policy",
    "quat_to_rpy", "rpy_to_quat", "tilt_angle",
    "DelayLine", "MotorModel", "MotorModelConfig", "clamp_to_envelope", "encoder_lsb_rad", "envelope_limit",
    "quantize_angle",
]
