"""How an action moves the arm: kinematic (the paper's) or through position servos and physics.

``control="kinematic"`` loads the scene as it is (no actuators, nothing integrated). ``control="position"``
adds one position actuator per joint to the loaded model (``mujoco.MjSpec``, so the shared MJCF and the
kinematic model's ``mjx.Data`` shapes stay as they were) and steps the physics ``substeps`` times per
control step, with gravity and the joints' damping and armature.

Gains, from UR's published limits for the UR5 (CB3) and the model's own inertia:

* ``forcerange`` = the joint torque limits: 150 Nm for the base, shoulder and elbow (size-3 joints) and
  28 Nm for the three wrists (size-1 joints). These are UR's figures, also in ROS ``ur_description``
  (``config/ur5/joint_limits.yaml``: ``max_effort`` 150, 150, 150, 28, 28, 28; ``max_velocity`` 180 deg/s
  for every joint).
* ``kp = torque_limit / action_scale``: the servo spends its whole torque on the largest error one action
  can open (4 degrees), so any reachable step is answered at full strength but never beyond the limit.
* ``kv = 2 sqrt(kp I)``, with I the joint's diagonal of the mass matrix at the home pose (armature
  included): critically damped there. (A damping set from the speed limit, torque_limit / 180 deg/s, was
  tried: it leaves the shoulder and base at a damping ratio ~0.3 and makes the wrists' explicit damping
  unstable at a 2.5 ms step.) The speed limit holds by the action bound instead: the target moves at most
  action_scale / control_dt = 2.79 rad/s < pi rad/s.

The integrator is Euler (joint damping implicit, the actuators' kv explicit), the same in MJX and in
MuJoCo C: ``implicitfast`` treats a torque-clamped actuator's kv differently in the two (C drops it, MJX
keeps it), which would make the cross-check disagree exactly when the servos saturate. Explicit kv is
stable while ``h kv / I < 2``: the wrist_3 joint (I ~ 0.010 kg m^2, kv ~ 4.0) needs h < 5 ms, so keep
``substeps`` >= 8 at the default 25 ms control step (10 by default: h = 2.5 ms).

The servo's target is carried in ``data.ctrl`` and moved by each action (``ctrl <- ctrl + delta``), not
re-anchored at the measured angle (``qpos + delta``): re-anchoring would let gravity pull the arm down by
its sag, gravity torque / kp (~0.02 rad at the shoulder), on every step, so a zero action would drift
(the shoulder ~0.25 rad in a second from home). Angles are wrapped to (-pi, pi] between control steps
only, the target shifted by the same whole turns, so the error the servo sees never jumps by 2 pi.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import geometry

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# 180 deg/s, every joint (rad/s); the torque limits are config.UR5_TORQUE_LIMIT.
UR5_MAX_JOINT_SPEED = math.pi


def home_inertia(mj_model: mujoco.MjModel, home_qpos: Any) -> np.ndarray:
    """Each joint's diagonal entry of the mass matrix at ``home_qpos`` (kg m^2, armature included)."""
    data = mujoco.MjData(mj_model)
    data.qpos[:] = home_qpos
    mujoco.mj_forward(mj_model, data)
    full = np.zeros((mj_model.nv, mj_model.nv))
    mujoco.mj_fullM(mj_model, data, full)
    return np.diag(full).copy()


def position_gains(cfg: EnvConfig, inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kp, kv) per joint: full torque at one action's largest error, critically damped at home."""
    kp = np.asarray(cfg.torque_limit, dtype=np.float64) / cfg.action_scale
    kv = 2.0 * np.sqrt(kp * inertia)
    return kp, kv


def load_model(cfg: EnvConfig) -> mujoco.MjModel:
    """The scene for ``cfg.control``: as the file has it (kinematic), or with the joints' position servos,
    ``opt.timestep = control_dt / substeps`` and the Euler integrator (position)."""
    if cfg.control == "kinematic":
        return mujoco.MjModel.from_xml_path(cfg.model_file)
    spec = mujoco.MjSpec.from_file(cfg.model_file)
    kp, kv = position_gains(cfg, home_inertia(spec.compile(), cfg.home_qpos))
    spec.option.timestep = cfg.physics_dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    for j, name in enumerate(JOINT_NAMES):
        act = spec.add_actuator()
        act.name = f"{name}_servo"
        act.target = name
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=float(kp[j]), kv=float(kv[j]))
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE  # the joints are unlimited, and so is the target
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-cfg.torque_limit[j], cfg.torque_limit[j]]
    return spec.compile()


def wrap_with_target(qpos: Any, ctrl: Any, xp: Any) -> tuple[Any, Any]:
    """``qpos`` wrapped to (-pi, pi] and the servo target shifted by the same whole turns (between
    control steps: the tracking error ``ctrl - qpos`` is kept, hinge kinematics are 2 pi periodic).
    Joints that need no wrap are left exactly as they are (a wrap through ``mod`` would round them)."""
    wrapped = geometry.wrap_angle(qpos, xp=xp)
    turns = xp.round((qpos - wrapped) / (2 * np.pi))
    return xp.where(turns == 0, qpos, wrapped), ctrl - turns * (2 * np.pi)
