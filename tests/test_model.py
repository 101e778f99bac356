"""Our UR5 really is a UR5: MuJoCo's kinematics of models/ur5 against Universal Robots' DH table."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mjx_safe_sac.config import HOME_EE, HOME_QPOS, SCENE_XML

# Universal Robots' published UR5 parameters (standard DH).
DH_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
DH_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
# UR's link masses (kg) and centres of mass in the DH frame of each link.
UR_MASSES = {
    "shoulder": 3.7,
    "upper_arm": 8.393,
    "forearm": 2.275,  # ROS value; UR's sheet says 2.33 (SPEC section 1)
    "wrist_1": 1.219,
    "wrist_2": 1.219,
    "wrist_3": 0.1879,
}
UR_COM = {
    "shoulder": (0.0, -0.02561, 0.00193),
    "upper_arm": (0.2125, 0.0, 0.11336),
    "forearm": (0.15, 0.0, 0.0265),
    "wrist_1": (0.0, -0.0018, 0.01634),
    "wrist_2": (0.0, 0.0018, 0.01634),
    "wrist_3": (0.0, 0.0, -0.001159),
}
LINKS = tuple(UR_MASSES)
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")


def dh_frames(q: np.ndarray) -> list[np.ndarray]:
    """World poses (4x4) of DH frames 1..6 for joint angles q (the DH base frame is the world)."""
    frames, pose = [], np.eye(4)
    for theta, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        link = np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        pose = pose @ link
        frames.append(pose)
    return frames


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(SCENE_XML))


@pytest.fixture(scope="module")
def random_poses(model: mujoco.MjModel) -> list[tuple[np.ndarray, mujoco.MjData]]:
    rng = np.random.default_rng(1234)
    poses = []
    for _ in range(50):
        data = mujoco.MjData(model)
        data.qpos[:] = rng.uniform(-np.pi, np.pi, model.nq)
        mujoco.mj_kinematics(model, data)
        poses.append((data.qpos.copy(), data))
    return poses


def test_ee_equals_dh_flange(model: mujoco.MjModel, random_poses: list) -> None:
    ee = model.site("ee").id
    for q, data in random_poses:
        flange = dh_frames(q)[-1]
        np.testing.assert_allclose(data.site_xpos[ee], flange[:3, 3], atol=1e-6, rtol=0)
        # The flange points along the site's y axis, which is the DH tool axis z6.
        site_y = data.site_xmat[ee].reshape(3, 3)[:, 1]
        np.testing.assert_allclose(site_y, flange[:3, 2], atol=1e-9)


def test_joint_axes_are_dh_z_axes(model: mujoco.MjModel, random_poses: list) -> None:
    # Joint i turns about z_{i-1} of the DH chain, through its origin line.
    for q, data in random_poses[:10]:
        frames = [np.eye(4)] + dh_frames(q)[:-1]
        for name, frame in zip(JOINTS, frames, strict=True):
            j = model.joint(name).id
            np.testing.assert_allclose(data.xaxis[j], frame[:3, 2], atol=1e-9)
            offset = data.xanchor[j] - frame[:3, 3]
            np.testing.assert_allclose(np.cross(offset, frame[:3, 2]), 0.0, atol=1e-9)


def test_link_masses_and_centres_of_mass_match_ur(model: mujoco.MjModel, random_poses: list) -> None:
    for name, mass in UR_MASSES.items():
        assert model.body(name).mass[0] == pytest.approx(mass, abs=1e-9), name
    for q, data in random_poses[:10]:
        for name, frame in zip(LINKS, dh_frames(q), strict=True):
            local = frame[:3, :3].T @ (data.xipos[model.body(name).id] - frame[:3, 3])
            np.testing.assert_allclose(local, UR_COM[name], atol=1e-9, err_msg=name)


def test_home_qpos_puts_ee_at_home_ee(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    data.qpos[:] = HOME_QPOS
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.site_xpos[model.site("ee").id], HOME_EE, atol=1e-6, rtol=0)
    np.testing.assert_allclose(dh_frames(np.asarray(HOME_QPOS))[-1][:3, 3], HOME_EE, atol=1e-6, rtol=0)


def test_model_is_unlimited_and_contact_free(model: mujoco.MjModel) -> None:
    # The task's angles wrap to (-pi, pi] and its costs are analytic: no joint limits, no contacts.
    assert model.nq == model.nv == 6
    assert not model.jnt_limited.any()
    assert not model.geom_contype.any() and not model.geom_conaffinity.any()
    assert all(model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH for g in range(model.ngeom))
