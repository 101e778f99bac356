"""``control="position"``: UR5 position servos stepped by MJX physics, against MuJoCo C, and the kinematic
default unchanged."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_safe_sac.config import HOME_QPOS, UR5_TORQUE_LIMIT, ConfigError, EnvConfig
from mjx_safe_sac.envs import actuation
from mjx_safe_sac.envs.env import SafeReachEnv, batch_reset
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv
from mjx_safe_sac.train_cli import build_parser, config_from_args

# Short episodes, so the side-by-side rollout crosses several auto-resets.
CFG = EnvConfig(control="position", max_episode_steps=60)
AS = CFG.action_scale


@pytest.fixture(scope="module")
def env() -> SafeReachEnv:
    return SafeReachEnv(CFG)


@pytest.fixture(scope="module")
def step(env: SafeReachEnv):
    return jax.jit(env.step)


def test_servos_exist_only_under_position_control(env: SafeReachEnv) -> None:
    kinematic = actuation.load_model(EnvConfig())
    assert (kinematic.nu, kinematic.opt.timestep) == (0, 0.025)  # the scene file as it is
    m = env.mj_model
    assert m.nu == 6 and m.opt.timestep == pytest.approx(0.025 / 10)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    kp = np.asarray(UR5_TORQUE_LIMIT) / AS
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], kp)
    np.testing.assert_allclose(m.actuator_biasprm[:, :2], np.stack([np.zeros(6), -kp], axis=1))
    # kv critically damps each joint at home: kv = 2 sqrt(kp I).
    inertia = actuation.home_inertia(kinematic, HOME_QPOS)
    np.testing.assert_allclose(-m.actuator_biasprm[:, 2], 2 * np.sqrt(kp * inertia))
    np.testing.assert_array_equal(m.actuator_forcerange[:, 1], UR5_TORQUE_LIMIT)
    np.testing.assert_array_equal(m.actuator_forcelimited, 1)
    assert [m.joint(j).id for j in m.actuator_trnid[:, 0]] == list(range(6))


def test_the_kinematic_default_is_unchanged_bit_for_bit() -> None:
    """A default rollout equals one with control="kinematic" spelled out, leaf for leaf, and its state
    holds no servo arrays (the checkpointed pytree keeps its shapes)."""
    results = []
    for cfg in (EnvConfig(max_episode_steps=30), EnvConfig(max_episode_steps=30, control="kinematic")):
        env = SafeReachEnv(cfg)
        state = batch_reset(env, jax.random.PRNGKey(3), 3)
        actions = jax.random.uniform(jax.random.PRNGKey(4), (70, 3, 6), minval=-1.2, maxval=1.2)
        rollout = jax.jit(
            lambda s, a, env=env: jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, s, a)
        )
        results.append(rollout(state, actions)[1])
    for a, b in zip(jax.tree.leaves(results[0]), jax.tree.leaves(results[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert results[0].data.ctrl.shape == (70, 3, 0)


def test_a_step_is_held_and_gravity_sags_by_torque_over_kp(env: SafeReachEnv, step) -> None:
    """One full action, then zeros: the target home + action_scale is held. The joints settle within 5%
    of the step in 8 control steps (0.2 s; ~3% measured) and 1% in 12; at rest the error left is the
    gravity torque over kp (the servos have no gravity compensation)."""
    state = step(env.reset(jax.random.PRNGKey(0)), jnp.ones(6))
    target = np.asarray(state.data.ctrl)
    np.testing.assert_allclose(target, np.asarray(HOME_QPOS) + AS, rtol=0, atol=1e-6)
    path = [np.asarray(state.data.qpos)]
    for _ in range(29):
        state = step(state, jnp.zeros(6))
        path.append(np.asarray(state.data.qpos))
    final = path[-1]
    assert np.abs(np.asarray(state.data.qvel)).max() < 1e-3  # at rest
    settle = np.abs(np.array(path) - final).max(axis=1) / AS
    assert settle[7] < 0.05 and settle[11] < 0.01, settle
    np.testing.assert_array_equal(np.asarray(state.data.ctrl), target)  # zero actions leave the target

    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = final
    mujoco.mj_forward(env.mj_model, d)
    sag = d.qfrc_bias / env.mj_model.actuator_gainprm[:, 0]  # qvel ~ 0: qfrc_bias is gravity
    np.testing.assert_allclose(target - final, sag, rtol=0, atol=1e-4)
    assert 0.015 < abs(sag[1]) < 0.03  # the shoulder carries the arm: ~1.2 degrees


def test_zero_actions_hold_the_home_pose(env: SafeReachEnv, step) -> None:
    """The target stays at home, so gravity pulls the arm only to its sag and no further (a target
    re-anchored at the measured angle would drift by the sag every step)."""
    state = env.reset(jax.random.PRNGKey(0))
    qpos = []
    for _ in range(40):
        state = step(state, jnp.zeros(6))
        qpos.append(np.asarray(state.data.qpos))
    drift = np.abs(np.array(qpos) - np.asarray(HOME_QPOS)).max(axis=(0, 1))
    assert drift < 0.03, drift
    np.testing.assert_allclose(qpos[-1], qpos[-10], rtol=0, atol=1e-4)  # settled


def test_angles_wrap_between_steps_with_the_target(env: SafeReachEnv, step) -> None:
    """A joint driven through +pi comes back as about -pi, its target shifted by the same turn: the
    servo sees the same small error, so the joint keeps advancing one increment per step (the light
    wrist settles within a step: it moves in a staircase behind the stepped target)."""
    state = env.reset(jax.random.PRNGKey(0))
    q0 = state.data.qpos.at[5].set(np.pi - 0.1)
    state = state.replace(data=state.data.replace(qpos=q0, ctrl=q0))
    angles = [np.pi - 0.1]
    for _ in range(6):
        state = step(state, jnp.zeros(6).at[5].set(1.0))
        angles.append(float(state.data.qpos[5]))
        assert abs(float(state.data.qvel[5])) < np.pi  # no kick at the wrap
    assert angles[1] > 0 and angles[-1] < 0 and all(-np.pi < a <= np.pi for a in angles)
    advance = np.mod(np.diff(angles), 2 * np.pi)
    np.testing.assert_allclose(advance[2:], AS, rtol=0.1)
    error = float(state.data.ctrl[5] - state.data.qpos[5])
    assert 0 < error < 0.2 * AS


def test_wrap_with_target_keeps_the_error() -> None:
    qpos = np.array([3.0, 3.2, -3.3, 10.0, 0.1, -7.0])
    ctrl = qpos + np.array([0.05, -0.02, 0.3, 0.0, 0.01, -0.06])
    wrapped, shifted = actuation.wrap_with_target(qpos, ctrl, np)
    assert np.all((wrapped > -np.pi) & (wrapped <= np.pi))
    np.testing.assert_allclose(shifted - wrapped, ctrl - qpos, atol=1e-12)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(qpos), atol=1e-12)


def test_mjx_physics_equals_mujoco_c(env: SafeReachEnv) -> None:
    """Four MJX envs and four Gymnasium twins (MuJoCo C, float64) side by side for 240 control steps
    (2,400 physics steps) of random actions, full-scale stretches that saturate the servos included,
    over several episode resets. Measured: |qpos| within 4e-6 rad, |qvel| and the observation within
    4e-5; the bounds are ~10x that. MJX integrates the same equations in float32 (2.4e-7 is one float32
    step at pi), so a per-substep rounding compounding over an episode's 600 substeps is what is left."""
    n = 4
    batched = jax.jit(jax.vmap(env.step))
    state = batch_reset(env, jax.random.PRNGKey(0), n)
    twins = [SafeReachGymEnv(CFG) for _ in range(n)]
    for twin in twins:
        twin.reset(seed=0)
    rng = np.random.default_rng(1)
    worst = {"qpos": 0.0, "qvel": 0.0, "obs": 0.0}
    resets = 0
    for t in range(240):
        action = rng.uniform(-1, 1, (n, 6)).astype(np.float32)
        if t % 30 < 10:
            action = np.sign(action)  # full-scale: torque-limited servos
        state = batched(state, jnp.asarray(action))
        for i, twin in enumerate(twins):
            obs, reward, terminated, truncated, info = twin.step(action[i])
            worst["obs"] = max(worst["obs"], np.abs(np.asarray(state.info["final_obs"][i]) - obs).max())
            assert float(state.reward[i]) == pytest.approx(reward, abs=1e-4)
            assert float(state.cost[i]) == info["cost"]
            assert bool(state.done[i]) == (terminated or truncated)
            if terminated or truncated:
                twin.reset()
                resets += 1
                continue
            worst["qpos"] = max(worst["qpos"], np.abs(np.asarray(state.data.qpos[i]) - twin.data.qpos).max())
            worst["qvel"] = max(worst["qvel"], np.abs(np.asarray(state.data.qvel[i]) - twin.data.qvel).max())
    assert resets >= 8
    assert worst["qpos"] < 5e-5 and worst["qvel"] < 5e-4 and worst["obs"] < 5e-4, worst


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"control": "torque"}, "control"),
        ({"control": "position", "substeps": 0}, "substeps"),
        ({"substeps": 2.5}, "substeps"),
        ({"torque_limit": (150.0, 150.0, 150.0, 28.0, 28.0)}, "torque_limit"),
        ({"torque_limit": (150.0, 150.0, 150.0, 28.0, 28.0, 0.0)}, "torque_limit"),
    ],
)
def test_bad_values_name_their_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}:"):
        EnvConfig(**kwargs)


def test_the_flags(capsys) -> None:
    args = build_parser().parse_args(
        ["--control", "position", "--substeps", "20", "--torque-limit", *"1 2 3 4 5 6".split()]
    )
    env = config_from_args(args).env
    assert (env.control, env.substeps, env.torque_limit) == ("position", 20, (1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--control", "torque"])
    assert exc.value.code == 2 and "--control" in capsys.readouterr().err
