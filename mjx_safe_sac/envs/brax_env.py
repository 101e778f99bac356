"""Our task as a ``brax.envs.Env``, so Brax's own trainers (SAC, PPO) can run on it.

Optional: needs ``pip install -e ".[brax]"``; nothing else in the package imports this module.

The physics and the task are ``env.SafeReachEnv``'s, step for step: the same observation, reward, cost and
auto-reset (the arm goes home, the obstacle keeps moving). Brax's ``State`` carries them as

- ``pipeline_state``: the MJX ``Data``;
- ``metrics``: this step's ``cost`` (the indicator of Eq. 7), ``collided`` and ``reached_goal``;
- ``info``: the obstacle's position and velocity, the episode's running totals, ``truncation`` (1.0 on a
  time-limit end, which Brax's SAC masks out of its critic loss) and ``steps`` (the episode's length so
  far, read by Brax's evaluator).

Brax's default training wrapper must not be used: its ``AutoResetWrapper`` restores the *first* state's
observation on every episode end, which would put the obstacle's part of the observation back at its
start while the obstacle itself keeps moving. Pass ``wrap_env_fn=brax_env.wrap_for_training`` to Brax's
``train`` functions instead: it only vectorizes, because this env resets itself and truncates at its own
``max_episode_steps``.

Brax 0.14.2 calls ``jax.device_put_replicated``, which jax 0.10 removed (google/brax#671). Importing this
module adds a stand-in to ``jax`` when it is missing (``install_jax_shims``), so Brax's trainers run on
our pinned jax without a downgrade.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import VmapWrapper

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import env as safe_env

STEP_METRICS = ("cost", "collided", "reached_goal")


class SafeReachBraxEnv(Env):
    """``env.SafeReachEnv`` behind Brax's ``reset(rng) -> State`` / ``step(state, action) -> State``."""

    def __init__(self, cfg: EnvConfig | None = None) -> None:
        self.task = safe_env.SafeReachEnv(cfg)

    @property
    def observation_size(self) -> int:
        return self.task.observation_size

    @property
    def action_size(self) -> int:
        return self.task.action_size

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        return _to_brax(self.task.reset(rng))

    def step(self, state: State, action: jax.Array) -> State:
        return _to_brax(self.task.step(_from_brax(state), action))


def _to_brax(s: safe_env.State) -> State:
    metrics = {
        "cost": s.cost,
        "collided": s.metrics["collided"],
        "reached_goal": s.metrics["reached_goal"],
    }
    info = {
        "task": s.info,
        "episode": {k: v for k, v in s.metrics.items() if k not in ("collided", "reached_goal")},
        "truncation": s.info["truncated"].astype(jnp.float32),
        "steps": s.metrics["episode_length"],
    }
    return State(pipeline_state=s.data, obs=s.obs, reward=s.reward, done=s.done, metrics=metrics, info=info)


def _from_brax(s: State) -> safe_env.State:
    episode = dict(s.info["episode"])
    episode["collided"] = s.metrics["collided"]
    episode["reached_goal"] = s.metrics["reached_goal"]
    return safe_env.State(
        data=s.pipeline_state,
        obs=s.obs,
        reward=s.reward,
        cost=s.metrics["cost"],
        done=s.done,
        metrics=episode,
        info=s.info["task"],
    )


def wrap_for_training(
    env: Env, episode_length: int = 3000, action_repeat: int = 1, randomization_fn: Any = None
) -> Wrapper:
    """Brax's ``wrap_env_fn`` for this env: vectorize only (see the module docstring).

    ``episode_length`` only sets how long Brax's evaluator unrolls; the env truncates at its own
    ``max_episode_steps``.
    """
    if action_repeat != 1:
        raise ValueError(f"action_repeat must be 1 for this env, got {action_repeat}")
    if randomization_fn is not None:
        raise ValueError("domain randomization is not supported by this env")
    del episode_length
    return VmapWrapper(env)


def install_jax_shims() -> None:
    """Give ``jax`` back ``device_put_replicated`` (removed in jax 0.10), which Brax's trainers call."""
    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x: Any, devices: list) -> Any:
        # One copy per device along a new leading axis, laid out the way pmap expects its inputs.
        mesh = jax.sharding.Mesh(np.array(devices), ("devices",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
        return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated


install_jax_shims()
