"""Forward kinematics of the arm's serial chain of hinges: the bodies' centres of mass and the sites, what
the task reads from MuJoCo's ``mj_kinematics`` (``xipos``, ``site_xpos``), written out for one chain.

Why not ``mjx.kinematics`` under kinematic control: it derives every frame of every body, geom and site
through MJX's generic scan over the body tree, and tracing and compiling it was half of the cost of
building a training program. Building the default training iteration (trace, lower, compile) took
16.6-20.0 s with it and 8.7-8.9 s with this at XLA level 0, the tests' level; 33.5 s and 23.0 s at XLA's
default level (on this project's 2-core machine, nothing else running). It is as accurate:
1.5e-7 m from MuJoCo C in float32 at 256 random poses, against 2.4e-7 for MJX (tests/test_kinematics.py
checks it against MuJoCo C). Position control still steps ``mjx.step``, which needs all of ``mjx.Data``.

The equations are MuJoCo's: a body's frame is its parent's moved by the body's ``pos`` and ``quat``, then
turned about each hinge by ``qpos - qpos0`` around the joint's anchor; a centre of mass or site is its
body's frame applied to its local position.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


class Chain(NamedTuple):
    """The constants of a chain of hinges (host numpy, float32), in MuJoCo's body order."""

    bodies: tuple[int, ...]  # the bodies computed: the world's descendants through joints, in order
    parent: tuple[int, ...]  # each body's parent (0: the world)
    pos: np.ndarray  # (nbody, 3) body position in its parent's frame
    rot: np.ndarray  # (nbody, 3, 3) body orientation in its parent's frame
    ipos: np.ndarray  # (nbody, 3) centre of mass in the body's frame
    hinge: tuple[tuple[int, np.ndarray, np.ndarray, float] | None, ...]  # (qpos address, axis, anchor, qpos0)
    sites: tuple[int, ...]  # the sites on computed bodies
    site_body: tuple[int, ...]
    site_pos: np.ndarray  # (nsite, 3) in its body's frame


def chain_from_model(model: mujoco.MjModel) -> Chain:
    """Read the chain from a compiled model. A ValueError names what this does not cover: joints other
    than hinges, more than one joint on a body, or a moving (mocap) body with children."""
    if np.any(model.jnt_type != mujoco.mjtJoint.mjJNT_HINGE):
        raise ValueError("kinematics.chain_from_model: every joint must be a hinge")
    if np.any(np.bincount(model.jnt_bodyid, minlength=model.nbody) > 1):
        raise ValueError("kinematics.chain_from_model: at most one joint per body")
    mocap = {b for b in range(model.nbody) if model.body_mocapid[b] >= 0}
    if any(int(model.body_parentid[b]) in mocap for b in range(1, model.nbody)):
        raise ValueError("kinematics.chain_from_model: a mocap body has children")
    joint_of = {int(model.jnt_bodyid[j]): j for j in range(model.njnt)}
    rot = np.zeros((model.nbody, 9))
    for b in range(model.nbody):
        mujoco.mju_quat2Mat(rot[b], model.body_quat[b])
    hinge = []
    for b in range(model.nbody):
        j = joint_of.get(b)
        hinge.append(
            None
            if j is None
            else (
                int(model.jnt_qposadr[j]),
                model.jnt_axis[j].astype(np.float32),
                model.jnt_pos[j].astype(np.float32),
                float(model.qpos0[model.jnt_qposadr[j]]),
            )
        )
    # Mocap bodies (the goal and obstacle markers) move by mocap_pos, not qpos: not computed here.
    bodies = tuple(b for b in range(1, model.nbody) if b not in mocap)
    sites = tuple(s for s in range(model.nsite) if int(model.site_bodyid[s]) in bodies)
    return Chain(
        bodies=bodies,
        parent=tuple(int(p) for p in model.body_parentid),
        pos=model.body_pos.astype(np.float32),
        rot=rot.reshape(-1, 3, 3).astype(np.float32),
        ipos=model.body_ipos.astype(np.float32),
        hinge=tuple(hinge),
        sites=sites,
        site_body=tuple(int(model.site_bodyid[s]) for s in sites),
        site_pos=model.site_pos[list(sites)].astype(np.float32).reshape(-1, 3),
    )


def _axis_rotation(axis: np.ndarray, angle: jax.Array) -> jax.Array:
    """(3, 3) rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]], np.float32)
    return np.eye(3, dtype=np.float32) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def forward(chain: Chain, qpos: jax.Array, xipos: jax.Array, site_xpos: jax.Array) -> tuple[Any, Any]:
    """``(xipos, site_xpos)`` at ``qpos``: the chain's rows computed, the other rows (mocap bodies, the
    world) kept from the given arrays, as ``mj_kinematics`` would leave them with unchanged mocap poses."""
    frame_pos: dict[int, Any] = {0: np.zeros(3, np.float32)}
    frame_rot: dict[int, Any] = {0: np.eye(3, dtype=np.float32)}
    for b in chain.bodies:
        p = chain.parent[b]
        pos = frame_pos[p] + frame_rot[p] @ chain.pos[b]
        rot = frame_rot[p] @ chain.rot[b]
        if chain.hinge[b] is not None:
            address, axis, anchor, qpos0 = chain.hinge[b]
            turned = rot @ _axis_rotation(axis, qpos[address] - qpos0)
            pos = pos + rot @ anchor - turned @ anchor  # the anchor stays where it was
            rot = turned
        frame_pos[b], frame_rot[b] = pos, rot
    bodies = list(chain.bodies)
    com = jnp.stack([frame_pos[b] + frame_rot[b] @ chain.ipos[b] for b in bodies])
    xipos = xipos.at[np.asarray(bodies)].set(com)
    if chain.sites:
        sites = jnp.stack([frame_pos[b] + frame_rot[b] @ p for b, p in zip(chain.site_body, chain.site_pos)])
        site_xpos = site_xpos.at[np.asarray(chain.sites)].set(sites)
    return xipos, site_xpos
