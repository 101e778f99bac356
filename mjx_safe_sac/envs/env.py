"""The UR5 safe-reaching task in MJX: one environment, pure ``reset``/``step``, batched with ``jax.vmap``.

Control is kinematic by default, as in the paper: ``qpos <- wrap(qpos + action_scale * action)``, then the
chain's forward kinematics (``kinematics.py``: the bodies' centres of mass and the end-effector site).
``control="position"`` moves position servos' target by the same increment and steps the physics
``substeps`` times with ``mjx.step`` instead (``actuation.py``). The obstacle moves every step and never
resets; when an episode ends (collision, goal, or time limit) ``step`` puts the arm back home in the same
call and leaves the obstacle where it is.

Episode bookkeeping works like this: ``metrics`` hold running totals of the current episode including this
step, so on a step with ``done`` they are the finished episode's totals; the next step starts them from 0.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# MJX prints "Failed to import warp" to stdout when the optional GPU backend is absent (it is not needed
# on CPU): keep that out of our CLIs' output.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import actuation, geometry, kinematics, task


@struct.dataclass
class State:
    # physics data after this step (home pose on a step that ended an episode); under kinematic control only
    # qpos, qvel, xipos and site_xpos follow the arm (what the task reads), the other frames stay at home
    data: mjx.Data
    obs: jax.Array  # (observation_size,) observation the policy acts on next: 51 with one obstacle
    reward: jax.Array  # ()
    cost: jax.Array  # () the true indicator, 1.0 if a point of L is inside H (see learner_cost for noise)
    done: jax.Array  # () 1.0 if this step ended the episode (terminal or truncated)
    metrics: dict[str, jax.Array]  # running episode totals, see module docstring
    info: dict[str, jax.Array]  # obstacle state, flags, the pre-reset observation; key, observed_cost
    # (the obstacle state, info["obstacle_pos"] and info["obstacle_vel"], is (3,) for one obstacle as it
    # always was, and (K, 3) for cfg.num_obstacles = K > 1)


METRIC_KEYS = ("episode_return", "episode_length", "episode_violations", "collided", "reached_goal")
# With cost noise on, the running count of steps whose observed (noisy) cost was 1; episode_violations
# stays the true count.
OBSERVED_VIOLATIONS = "episode_observed_violations"


def metric_keys(cfg: EnvConfig) -> tuple[str, ...]:
    """The keys of ``State.metrics`` under ``cfg``: METRIC_KEYS, and OBSERVED_VIOLATIONS with cost noise."""
    return METRIC_KEYS + ((OBSERVED_VIOLATIONS,) if cfg.cost_noise != "none" else ())


def learner_cost(state: State) -> jax.Array:
    """The cost the learner sees (what goes into the replay buffer): the noisy one when ``cost_noise`` is
    on, else the true ``state.cost``. Metrics count ``state.cost``."""
    return state.info.get("observed_cost", state.cost)


class SafeReachEnv:
    """UR5 reaching a fixed goal while a sphere sweeps back and forth through its path."""

    def __init__(self, cfg: EnvConfig | None = None) -> None:
        self.cfg = cfg or EnvConfig()
        self.mj_model = actuation.load_model(self.cfg)
        self.index = task.model_index(self.mj_model)
        # This process's own device: MJX's default, jax.devices()[0], belongs to process 0 in a
        # multi-process run, and a constant on it cannot be compiled into the others' programs.
        device = jax.local_devices()[0]
        self.model = mjx.put_model(self.mj_model, device=device)
        self._chain = kinematics.chain_from_model(self.mj_model)

        # The home pose never changes: compute its kinematics once with MuJoCo C, so an auto-reset is a
        # select instead of a second kinematics pass per step.
        home = mujoco.MjData(self.mj_model)
        home.qpos[:] = self.cfg.home_qpos
        if self.mj_model.nu:  # position control: the servos hold home
            home.ctrl[:] = self.cfg.home_qpos
        mujoco.mj_kinematics(self.mj_model, home)
        self.home_data = mjx.put_data(self.mj_model, home, device=device)
        self._home_points = jnp.asarray(
            task.link_points(home.xipos, home.site_xpos, self.index, np), dtype=jnp.float32
        )
        self._home_com = jnp.asarray(task.arm_com(home.xipos, self.index, np), dtype=jnp.float32)
        self._phase_steps = task.obstacle_phase_steps(self.cfg)
        self._phase_offsets = task.phase_offsets(self.cfg)
        self._low = jnp.asarray(self.cfg.obstacle_low, dtype=jnp.float32)
        self._high = jnp.asarray(self.cfg.obstacle_high, dtype=jnp.float32)

    @property
    def observation_size(self) -> int:
        return task.env_observation_size(self.cfg)

    @property
    def action_size(self) -> int:
        return task.ACTION_SIZE

    # -- the obstacle ---------------------------------------------------------------------------------

    def move_obstacle(
        self, pos: jax.Array, vel: jax.Array, draws: task.StepDraws | None = None
    ) -> tuple[jax.Array, jax.Array]:
        return task.move_obstacle(self.cfg, pos, vel, self._low, self._high, jnp, draws)

    def _move_with_key(
        self, pos: jax.Array, vel: jax.Array, key: jax.Array | None
    ) -> tuple[jax.Array, jax.Array, jax.Array | None]:
        """One step of the motion, taking this step's draws from ``key`` (None: no key carried)."""
        if key is None:
            return (*self.move_obstacle(pos, vel), None)
        key, draws = task.next_draws(self.cfg, key)
        return (*self.move_obstacle(pos, vel, draws), key)

    def initial_obstacle(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The obstacle's (position, velocity) that ``reset(key)`` starts from."""
        pos, vel, _ = self._initial_obstacle(key)
        return pos, vel

    def _initial_obstacle(self, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array | None]:
        """(position, velocity, the env's key after the start's draws; None when the config needs none)."""
        return self._clear_start(*self._phase_start(key))

    def _phase_start(self, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array | None]:
        """The obstacles at their start phase (``obstacle_phase``), before ``_clear_start``."""
        stream = task.stream_key(key) if task.needs_key(self.cfg) else None
        pos = task.stack_obstacles(self.cfg, jnp.asarray(self.cfg.obstacle_start, dtype=jnp.float32), jnp)
        vel = task.stack_obstacles(self.cfg, jnp.asarray(self.cfg.obstacle_velocity, dtype=jnp.float32), jnp)
        if self.cfg.obstacle_motion in ("orbit", "figure_eight"):  # along the path from the start
            vel = task.path_velocity(self.cfg, pos, jnp)
        if self.cfg.obstacle_motion == "random_bounce":  # the first leg's direction and speed
            stream, draws = task.next_draws(self.cfg, stream)
            vel = task.initial_velocity(self.cfg, draws, jnp)
        if self.cfg.num_obstacles > 1:
            # Obstacle k advanced its own number of steps: k/K of a period ("start"), or a random phase
            # each (split keys, so each obstacle's count is its own draw).
            if self.cfg.obstacle_phase == "random":
                keys = jax.random.split(key, self.cfg.num_obstacles)
                steps = jax.vmap(lambda k: jax.random.randint(k, (), 0, self._phase_steps))(keys)
            else:
                steps = jnp.asarray(self._phase_offsets, dtype=jnp.int32)
            return self._advance(pos, vel, stream, steps)
        if self.cfg.obstacle_phase == "random":
            # A phase along the obstacle's own path: advance it a random number of steps from the start.
            steps = jax.random.randint(key, (), 0, self._phase_steps)
            pos, vel, stream = jax.lax.fori_loop(
                0, steps, lambda _, pvk: self._move_with_key(*pvk), (pos, vel, stream)
            )
        return pos, vel, stream

    def _clear_start(
        self, pos: jax.Array, vel: jax.Array, stream: jax.Array | None, active: jax.Array | bool = True
    ) -> tuple[jax.Array, jax.Array, jax.Array | None]:
        """``obstacle_start_clearance``: where ``active`` (an episode starts), move the obstacles still too
        near the home pose on along their paths (all drawing every step, as a step of the env does) until
        none is, for at most one period."""
        if self.cfg.obstacle_start_clearance <= 0:
            return pos, vel, stream

        def blocked(p: jax.Array) -> jax.Array:
            return task.start_blocked(self.cfg, self._home_points, p, jnp)

        def cond(c: tuple) -> jax.Array:
            return active & jnp.any(blocked(c[1])) & (c[0] < self._phase_steps)

        def body(c: tuple) -> tuple:
            t, p, v, k = c
            p2, v2, k2 = self._move_with_key(p, v, k)
            on = blocked(p)[..., None]
            return t + 1, jnp.where(on, p2, p), jnp.where(on, v2, v), k2

        _, pos, vel, stream = jax.lax.while_loop(cond, body, (jnp.int32(0), pos, vel, stream))
        return pos, vel, stream

    def _advance(
        self, pos: jax.Array, vel: jax.Array, stream: jax.Array | None, steps: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array | None]:
        """Move obstacle k ``steps[k]`` steps along its path, (K, 3) positions and velocities: all step
        together for max(steps) steps (drawing every step, as a step of the env does) and each keeps the
        state it had after its own count."""

        def one(t: jax.Array, pvk: tuple) -> tuple:
            p, v, k = pvk
            p2, v2, k2 = self._move_with_key(p, v, k)
            on = (t < steps)[:, None]
            return jnp.where(on, p2, p), jnp.where(on, v2, v), k2

        return jax.lax.fori_loop(0, jnp.max(steps), one, (pos, vel, stream))

    # -- reset / step ---------------------------------------------------------------------------------

    def _home_quantities(self, obstacle_pos: jax.Array, obstacle_vel: jax.Array) -> task.StepQuantities:
        zeros = jnp.zeros(task.ACTION_SIZE, dtype=jnp.float32)
        return task.step_quantities(
            self.cfg,
            self._home_points,
            self._home_com,
            self.home_data.qpos,
            zeros,
            obstacle_pos,
            jnp,
            obstacle_vel,
        )

    def reset(self, key: jax.Array) -> State:
        """Arm at home, obstacle at its start (or a random phase of its path)."""
        obstacle_pos, obstacle_vel, stream = self._initial_obstacle(key)
        home = self._home_quantities(obstacle_pos, obstacle_vel)
        zero = jnp.zeros((), dtype=jnp.float32)
        false = jnp.zeros((), dtype=bool)
        info = {
            "obstacle_pos": obstacle_pos,
            "obstacle_vel": obstacle_vel,
            "final_obs": home.obs,
            "terminated": false,
            "truncated": false,
        }
        # Only the configs that draw random numbers carry a key (and, with noise, the observed cost), so
        # the default state, and the checkpoints made of it, keep their shape.
        if stream is not None:
            info["key"] = stream
        if self.cfg.cost_noise != "none":
            info["observed_cost"] = zero
        return State(
            data=self.home_data,
            obs=home.obs,
            reward=zero,
            cost=zero,
            done=zero,
            metrics={k: zero for k in metric_keys(self.cfg)},
            info=info,
        )

    def step(self, state: State, action: jax.Array) -> State:
        """Apply a joint-angle increment, move the obstacle, score the step, auto-reset the arm."""
        delta = self.cfg.action_scale * jnp.clip(action, -1.0, 1.0)
        if self.cfg.control == "position":
            data = self._servo(state.data, delta)
        else:
            qpos = geometry.wrap_angle(state.data.qpos + delta)
            xipos, site_xpos = kinematics.forward(self._chain, qpos, state.data.xipos, state.data.site_xpos)
            data = state.data.replace(
                qpos=qpos, qvel=delta / self.cfg.control_dt, xipos=xipos, site_xpos=site_xpos
            )
        key, draws = None, None
        if task.needs_key(self.cfg):  # this step's draws, from the env's own key
            key, draws = task.next_draws(self.cfg, state.info["key"])
        obstacle_pos, obstacle_vel = self.move_obstacle(
            state.info["obstacle_pos"], state.info["obstacle_vel"], draws
        )

        points = task.link_points(data.xipos, data.site_xpos, self.index, jnp)
        com = task.arm_com(data.xipos, self.index, jnp)
        now = task.step_quantities(
            self.cfg, points, com, data.qpos, data.qvel, obstacle_pos, jnp, obstacle_vel
        )

        # Running totals restart on the step after an episode ended.
        keep = 1.0 - state.done
        length = state.metrics["episode_length"] * keep + 1.0
        terminated = now.collided | now.reached_goal
        truncated = (length >= self.cfg.max_episode_steps) & ~terminated
        done = terminated | truncated

        # Auto-reset: the arm goes home, the obstacle keeps moving (moved on past the home pose first, with
        # obstacle_start_clearance, so the next episode does not open inside it; this step's numbers above
        # saw it where it was).
        if self.cfg.obstacle_start_clearance > 0:
            obstacle_pos, obstacle_vel, key = self._clear_start(obstacle_pos, obstacle_vel, key, done)
        home = self._home_quantities(obstacle_pos, obstacle_vel)
        data = jax.tree.map(lambda h, d: jnp.where(done, h, d), self.home_data, data)
        obs = jnp.where(done, home.obs, now.obs)

        metrics = {
            "episode_return": state.metrics["episode_return"] * keep + now.reward,
            "episode_length": length,
            "episode_violations": state.metrics["episode_violations"] * keep + now.cost,
            "collided": now.collided.astype(jnp.float32),
            "reached_goal": now.reached_goal.astype(jnp.float32),
        }
        info = {
            "obstacle_pos": obstacle_pos,
            "obstacle_vel": obstacle_vel,
            "final_obs": now.obs,  # the observation this step reached, before any reset: next_obs for replay
            "terminated": terminated,
            "truncated": truncated,
        }
        if key is not None:
            info["key"] = key
        if self.cfg.cost_noise != "none":
            # What the learner is told; collisions, episode ends and the metrics above use the true cost.
            observed = task.observed_cost(self.cfg, points, obstacle_pos, now.cost, draws, jnp)
            info["observed_cost"] = observed
            metrics[OBSERVED_VIOLATIONS] = state.metrics[OBSERVED_VIOLATIONS] * keep + observed
        return State(
            data=data,
            obs=obs,
            reward=now.reward,
            cost=now.cost,
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=info,
        )

    def _servo(self, data: mjx.Data, delta: jax.Array) -> mjx.Data:
        """Position control: move the servos' target by ``delta`` and integrate ``substeps`` physics
        steps; then wrap the angles (target shifted alike) and recompute the kinematics, which
        ``mjx.step`` leaves at the last substep's starting pose."""
        data = data.replace(ctrl=data.ctrl + delta)
        data = jax.lax.fori_loop(0, self.cfg.substeps, lambda _, d: mjx.step(self.model, d), data)
        qpos, ctrl = actuation.wrap_with_target(data.qpos, data.ctrl, jnp)
        return mjx.kinematics(self.model, data.replace(qpos=qpos, ctrl=ctrl))


def batch_reset(env: SafeReachEnv, key: jax.Array, num_envs: int) -> State:
    """Reset ``num_envs`` environments with independent keys (vmap over leading axis).

    Compiled, so every leaf comes back committed to the device: a state built from eager ops would make
    the first compiled step see different argument shardings than later steps and compile twice.
    """
    return jax.jit(jax.vmap(env.reset))(jax.random.split(key, num_envs))


def batch_step(env: SafeReachEnv, state: State, action: jax.Array) -> State:
    """Step a batch of environments: state leaves and action have a leading env axis."""
    return jax.vmap(env.step)(state, action)


def unbatch(state: State, i: int) -> Any:
    """Environment ``i`` of a batched state (for inspection and tests)."""
    return jax.tree.map(lambda x: x[i], state)
