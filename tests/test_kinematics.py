"""kinematics.py against MuJoCo C's mj_kinematics: the UR5 chain at random poses, a chain with what the UR5
lacks (joint anchors off the body origin, a reference angle, a body without a joint, a site on the world),
and the models it refuses."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import actuation, kinematics

# Beside the UR5: an anchor off the body origin and a reference angle (qpos0 = 0.3), a body fixed to its
# parent, a site on the world and one on the last body, and a mocap body, whose row must be left alone.
GENERAL = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <site name="world_site" pos="0.1 0.2 0.3"/>
    <body name="a" pos="0.1 0 0.2" quat="0.9 0.1 0.3 0.2">
      <joint type="hinge" axis="0.3 0.4 0.5" pos="0.05 -0.02 0.1" ref="0.3"/>
      <geom type="sphere" size="0.05" pos="0.1 0 0" mass="1"/>
      <body name="fixed" pos="0 0.2 0" quat="0.7 0 0.7 0">
        <geom type="box" size="0.02 0.03 0.04" pos="0.01 0.02 0.05" mass="2"/>
        <body name="b" pos="0.3 0 0">
          <joint type="hinge" axis="1 0 0" pos="0 0.1 0"/>
          <geom type="capsule" size="0.02" fromto="0 0 0 0 0 0.3" mass="0.5"/>
          <site name="tip" pos="0 0 0.3"/>
        </body>
      </body>
    </body>
    <body name="marker" mocap="true" pos="0.5 0.5 0.5"><geom type="sphere" size="0.01" mass="0"/></body>
  </worldbody>
</mujoco>
"""


def check_against_mujoco(model: mujoco.MjModel, qpos: np.ndarray, atol: float) -> None:
    chain = kinematics.chain_from_model(model)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # the rows the chain does not compute: kept from here
    given = jnp.asarray(data.xipos, jnp.float32), jnp.asarray(data.site_xpos, jnp.float32)
    forward = jax.jit(jax.vmap(lambda q: kinematics.forward(chain, q, *given)))
    xipos, site_xpos = jax.device_get(forward(jnp.asarray(qpos, jnp.float32)))
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(xipos[i], data.xipos, atol=atol, rtol=0)
        np.testing.assert_allclose(site_xpos[i], data.site_xpos, atol=atol, rtol=0)


def test_the_ur5_chain_equals_mujoco_c():
    model = actuation.load_model(EnvConfig())
    qpos = np.random.default_rng(0).uniform(-np.pi, np.pi, (256, model.nq))
    # float32 against MuJoCo's float64, on a ~1 m arm (measured: 1.5e-7 m at most; mjx.kinematics 2.4e-7).
    check_against_mujoco(model, qpos, atol=1e-6)


def test_anchors_reference_angles_fixed_bodies_and_sites_equal_mujoco_c():
    model = mujoco.MjModel.from_xml_string(GENERAL)
    assert model.body_mocapid[model.body("marker").id] >= 0 and model.qpos0[0] == pytest.approx(0.3)
    qpos = np.random.default_rng(1).uniform(-np.pi, np.pi, (64, model.nq))
    check_against_mujoco(model, qpos, atol=1e-6)


@pytest.mark.parametrize(
    "body, message",
    [
        ('<body><joint type="slide"/><geom size="0.1" mass="1"/></body>', "every joint must be a hinge"),
        (
            '<body><joint axis="1 0 0"/><joint axis="0 1 0"/><geom size="0.1" mass="1"/></body>',
            "at most one joint per body",
        ),
        (
            '<body mocap="true"><body><joint/><geom size="0.1" mass="1"/></body></body>',
            "a mocap body has children",
        ),
    ],
)
def test_what_it_does_not_cover_is_refused_by_name(body, message):
    model = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{body}</worldbody></mujoco>")
    with pytest.raises(ValueError, match=message):
        kinematics.chain_from_model(model)
