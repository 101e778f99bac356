"""Saving and loading a run's final policy and critics (``params.msgpack``), written atomically."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from mjx_safe_sac.config import SACConfig
from mjx_safe_sac.losses import AgentState, init_agent

PARAMS_FILE = "params.msgpack"


class CheckpointError(RuntimeError):
    """A parameter or checkpoint file is missing, unreadable, or does not match the config."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same directory, fsync, then rename over ``path``: a crash leaves
    either the old file or the new one, never a partial one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def policy_params(agent: AgentState) -> dict[str, Any]:
    """The parts of an agent that evaluation and analysis need."""
    return {
        "actor_params": agent.actor_params,
        "critic_params": agent.critic_params,
        "cost_critic_params": agent.cost_critic_params,
        "lagrange_multiplier": agent.lagrange_multiplier,
    }


def save_params(path: Path, agent: AgentState) -> None:
    tree = jax.tree.map(np.asarray, policy_params(agent))
    atomic_write_bytes(Path(path), serialization.to_bytes(tree))


def load_params(path: Path, sac: SACConfig, obs_size: int, action_size: int) -> dict[str, Any]:
    """Load ``params.msgpack`` and check every array against the networks the config describes."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no parameter file")
    template = jax.tree.map(
        np.asarray, policy_params(init_agent(sac, obs_size, action_size, jax.random.PRNGKey(0)))
    )
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
    except Exception as exc:  # msgpack raises several unrelated types on corrupt input
        raise CheckpointError(f"{path}: unreadable parameter file ({type(exc).__name__}: {exc})") from None
    try:
        restored = serialization.from_state_dict(template, raw)
    except Exception as exc:
        raise CheckpointError(f"{path}: parameters do not match the config's networks ({exc})") from None
    for (kp, want), got in zip(
        jax.tree_util.tree_leaves_with_path(template), jax.tree_util.tree_leaves(restored)
    ):
        got = np.asarray(got)
        if got.shape != want.shape:
            raise CheckpointError(
                f"{path}: {jax.tree_util.keystr(kp)} has shape {got.shape}, the config needs {want.shape}"
            )
    return jax.tree.map(jnp.asarray, restored)
