"""The same task as a Gymnasium environment, on MuJoCo's C bindings and numpy float64.

It is the reference the MJX environment is checked against (tests/test_env_crosscheck.py), and it lets
users run the task with the libraries they already use (Stable-Baselines3, OmniSafe, CleanRL). Gymnasium
is the optional ``gym`` extra: ``import mjx_safe_sac`` never imports this module.

It mirrors ``env.SafeReachEnv.step`` step for step (action clip, angle wrap, kinematics, obstacle motion,
then the task quantities from ``task.step_quantities``; under ``control="position"`` the servos' target
moves and ``mujoco.mj_step`` runs ``substeps`` times in place of the wrap and kinematics, as in
``actuation.py``), with Gymnasium's conventions on top:

* ``terminated`` on a collision or on reaching the goal, ``truncated`` at ``max_episode_steps``;
* the cost is ``info["cost"]`` (1.0 while a point of L is inside the hazard shell H); ``SafetyGymnasiumEnv``
  gives it as ``step``'s third value instead, Safety-Gymnasium's 6-tuple;
* ``reset()`` puts the arm home and leaves the obstacle where it is (SPEC: it never resets), except on
  the first reset, a seeded reset, or with ``options={"reset_obstacle": True}``. The MJX env's
  auto-reset corresponds to calling ``reset()`` right after an episode ended.
* with ``num_obstacles`` K > 1 the observation is ``task.observation_size(K)`` long and
  ``info["obstacle_pos"]``/``info["obstacle_vel"]`` are (K, 3); ``self.data`` (what a render shows) has
  obstacle 0 only, as the scene has one obstacle body.
* with ``cost_noise`` on, ``info["observed_cost"]`` is the noisy cost a learner should be given, while
  ``info["cost"]`` stays the true one (as ``state.cost`` and ``state.info["observed_cost"]`` in MJX).

The random parts (``random_bounce``, cost noise) take their numbers from ``task.next_draws``, the same
``jax.random`` calls the MJX env makes, run on the host with a key this env keeps: a seeded
``reset(seed=s)`` starts from the key ``SafeReachEnv.reset(jax.random.PRNGKey(s))`` does, so the two draw
the same directions, speeds and noise step for step (with ``obstacle_phase="start"``: the random phase's
step count comes from Gymnasium's ``np_random`` here).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import mujoco
import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as exc:  # the optional extra is missing: say how to get it
    raise ImportError(
        "mjx_safe_sac.envs.gym_env needs gymnasium: pip install 'mjx-safe-sac[gym]' (or pip install gymnasium)"
    ) from exc

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import actuation, geometry, task

ENV_ID = "mjx_safe_sac/SafeReach-v0"


class SafeReachGymEnv(gymnasium.Env):
    """UR5 reaching a fixed goal while a sphere sweeps back and forth through its path (MuJoCo C)."""

    # One frame per control step: 40 frames per second of task time at the default control_dt (0.025 s);
    # an instance sets its own from its config.
    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1.0 / EnvConfig().control_dt)}

    def __init__(
        self,
        cfg: EnvConfig | None = None,
        render_mode: str | None = None,
        width: int = 320,
        height: int = 240,
        camera: str | int = "overview",
    ) -> None:
        """``render_mode="rgb_array"``: ``render()`` returns the current frame, (height, width, 3) uint8,
        drawn headless by ``envs.render.TaskRenderer`` (the obstacle, its shell red while the cost is 1,
        and the goal), so Gymnasium's ``RecordVideo`` and the like can wrap the env."""
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r}: expected None or one of {self.metadata['render_modes']}"
            )
        self.render_mode = render_mode
        self._render_size, self._camera = (width, height), camera
        self._renderer: Any = None  # made at the first render: GL is needed only then
        self._last_cost = 0.0
        self.cfg = cfg or EnvConfig()
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.cfg.control_dt)}
        self.model = actuation.load_model(self.cfg)
        self.data = mujoco.MjData(self.model)
        self.index = task.model_index(self.model)
        self.observation_space = spaces.Box(
            -np.inf, np.inf, shape=(task.env_observation_size(self.cfg),), dtype=np.float64
        )
        # float32 actions: what Stable-Baselines3 and most policies hand over; the env computes in float64.
        self.action_space = spaces.Box(-1.0, 1.0, shape=(task.ACTION_SIZE,), dtype=np.float32)

        self._home_qpos = np.asarray(self.cfg.home_qpos, dtype=np.float64)
        self._low = np.asarray(self.cfg.obstacle_low, dtype=np.float64)
        self._high = np.asarray(self.cfg.obstacle_high, dtype=np.float64)
        self._phase_steps = task.obstacle_phase_steps(self.cfg)
        self._phase_offsets = task.phase_offsets(self.cfg)
        home = mujoco.MjData(self.model)
        home.qpos[:] = self._home_qpos
        mujoco.mj_kinematics(self.model, home)
        self._home_points = task.link_points(home.xipos, home.site_xpos, self.index, np)
        self.obstacle_pos: np.ndarray | None = None  # set by the first reset
        self.obstacle_vel: np.ndarray | None = None
        self._key: jax.Array | None = None  # the env's random stream (only for configs that draw)
        self._next_draws = jax.jit(functools.partial(task.next_draws, self.cfg))
        self.elapsed_steps = 0
        self._obstacle_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "obstacle")
        self._obstacle_geoms = np.flatnonzero(self.model.geom_bodyid == self._obstacle_body)
        # The goal marker is fixed: place it once so a render of self.data shows it where the task has it.
        self.data.mocap_pos[self.index.goal_mocap] = self.cfg.goal

    # -- the obstacle ---------------------------------------------------------------------------------

    def _draws(self) -> task.StepDraws | None:
        """This step's random numbers (float64 copies of the float32 draws), advancing the key."""
        if self._key is None:
            return None
        self._key, draws = self._next_draws(self._key)
        return task.StepDraws(
            direction=np.asarray(draws.direction, dtype=np.float64),
            speed=np.asarray(draws.speed, dtype=np.float64),
            flip=bool(draws.flip),
            distance_noise=np.asarray(draws.distance_noise, dtype=np.float64),
            aim=np.asarray(draws.aim),
            aim_point=np.asarray(draws.aim_point, dtype=np.float64),
        )

    def _move(self, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return task.move_obstacle(self.cfg, pos, vel, self._low, self._high, np, self._draws())

    def _initial_obstacle(self, seed: int | None) -> tuple[np.ndarray, np.ndarray]:
        """The obstacle's start; a seed fixes the random stream (the MJX env's ``PRNGKey(seed)``'s)."""
        if task.needs_key(self.cfg):
            if seed is None:  # from the env's own generator, itself seeded or not by Gymnasium
                seed = int(self.np_random.integers(0, 2**31 - 1))
            self._key = task.stream_key(jax.random.PRNGKey(seed))
        pos = task.stack_obstacles(self.cfg, np.asarray(self.cfg.obstacle_start, dtype=np.float64), np)
        vel = task.stack_obstacles(self.cfg, np.asarray(self.cfg.obstacle_velocity, dtype=np.float64), np)
        if self.cfg.obstacle_motion in ("orbit", "figure_eight"):  # along the path from the start
            vel = task.path_velocity(self.cfg, pos, np)
        if self.cfg.obstacle_motion == "random_bounce":  # the first leg's direction and speed
            vel = task.initial_velocity(self.cfg, self._draws(), np)
        if self.cfg.num_obstacles > 1:
            # As the MJX env: obstacle k advanced by its own count, all stepping (and drawing) together.
            if self.cfg.obstacle_phase == "random":
                steps = self.np_random.integers(0, self._phase_steps, size=self.cfg.num_obstacles)
            else:
                steps = self._phase_offsets
            for t in range(int(np.max(steps))):
                moved_pos, moved_vel = self._move(pos, vel)
                on = (t < steps)[:, None]
                pos, vel = np.where(on, moved_pos, pos), np.where(on, moved_vel, vel)
            return pos, vel
        if self.cfg.obstacle_phase == "random":
            # Same construction as the MJX env: a random number of steps along the obstacle's own path.
            for _ in range(int(self.np_random.integers(0, self._phase_steps))):
                pos, vel = self._move(pos, vel)
        return pos, vel

    def _clear_start(self, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As the MJX env's: move the obstacles still too near the home pose on, for at most a period (at the
        first reset and at every later episode's start)."""
        if self.cfg.obstacle_start_clearance <= 0:
            return pos, vel
        for _ in range(self._phase_steps):
            blocked = task.start_blocked(self.cfg, self._home_points, pos, np)
            if not np.any(blocked):
                break
            moved_pos, moved_vel = self._move(pos, vel)
            on = np.asarray(blocked)[..., None]
            pos, vel = np.where(on, moved_pos, pos), np.where(on, moved_vel, vel)
        return pos, vel

    # -- Gymnasium API --------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Arm at home; the obstacle keeps moving, except on the first reset, a seeded one, or on request.

        A seeded reset restarts the obstacle too (its random phase included), so that the same seed gives
        the same episode, as Gymnasium promises; unseeded resets between episodes leave it moving.
        """
        super().reset(seed=seed)
        restart = seed is not None or (options or {}).get("reset_obstacle", False)
        if self.obstacle_pos is None or restart:
            self.obstacle_pos, self.obstacle_vel = self._clear_start(*self._initial_obstacle(seed))
        else:  # a later episode: as the MJX env's auto-reset, never opening inside the obstacle
            self.obstacle_pos, self.obstacle_vel = self._clear_start(self.obstacle_pos, self.obstacle_vel)
        self.elapsed_steps = 0
        self.data.qpos[:] = self._home_qpos
        self.data.qvel[:] = 0.0
        if self.model.nu:  # position control: the servos hold home, the clock restarts (as MJX's home data)
            self.data.ctrl[:] = self._home_qpos
            self.data.time = 0.0
        mujoco.mj_kinematics(self.model, self.data)
        self._place_obstacle()
        q = self._quantities()
        self._last_cost = float(q.cost)
        return q.obs, self._info(q)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply a joint-angle increment, move the obstacle, score the step (no auto-reset)."""
        if self.obstacle_pos is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64).reshape(task.ACTION_SIZE)
        delta = self.cfg.action_scale * np.clip(action, -1.0, 1.0)
        if self.cfg.control == "position":
            self.data.ctrl[:] += delta
            mujoco.mj_step(self.model, self.data, nstep=self.cfg.substeps)
            self.data.qpos[:], self.data.ctrl[:] = actuation.wrap_with_target(
                self.data.qpos, self.data.ctrl, np
            )
        else:
            self.data.qpos[:] = geometry.wrap_angle(self.data.qpos + delta, xp=np)
            self.data.qvel[:] = delta / self.cfg.control_dt
        mujoco.mj_kinematics(self.model, self.data)
        draws = self._draws()  # one split per step, as in the MJX env
        self.obstacle_pos, self.obstacle_vel = task.move_obstacle(
            self.cfg, self.obstacle_pos, self.obstacle_vel, self._low, self._high, np, draws
        )
        self._place_obstacle()
        q = self._quantities()
        self._last_cost = float(q.cost)
        self.elapsed_steps += 1
        terminated = bool(q.collided or q.reached_goal)
        truncated = self.elapsed_steps >= self.cfg.max_episode_steps and not terminated
        info = self._info(q)
        if self.cfg.cost_noise != "none":
            points = task.link_points(self.data.xipos, self.data.site_xpos, self.index, np)
            info["observed_cost"] = float(
                task.observed_cost(self.cfg, points, self.obstacle_pos, q.cost, draws, np)
            )
        return q.obs, float(q.reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The current frame under ``render_mode="rgb_array"`` (None without a render mode)."""
        if self.render_mode is None:
            return None
        if self.obstacle_pos is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            from mjx_safe_sac.envs import render

            width, height = self._render_size
            self._renderer = render.TaskRenderer(self.cfg, width, height, self._camera)
        pos = self.obstacle_pos if self.obstacle_pos.ndim == 1 else self.obstacle_pos[0]
        return self._renderer.render(self.data.qpos.copy(), pos, self._last_cost)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    # -- helpers --------------------------------------------------------------------------------------

    def _place_obstacle(self) -> None:
        """Move the obstacle's mocap body, so a render of ``self.data`` shows it where the task has it.

        Its frames are set directly (a mocap body on the world with identity orientation sits exactly at
        its mocap position, its geoms at their offsets from it): the arm's kinematics do not depend on
        the obstacle, so this keeps env.py's order (kinematics, then the obstacle) without a second
        kinematics pass.
        """
        pos = self.obstacle_pos if self.obstacle_pos.ndim == 1 else self.obstacle_pos[0]  # obstacle 0 of K
        self.data.mocap_pos[self.index.obstacle_mocap] = pos
        self.data.xpos[self._obstacle_body] = pos
        geoms = self._obstacle_geoms
        self.data.geom_xpos[geoms] = pos + self.model.geom_pos[geoms]

    def _quantities(self) -> task.StepQuantities:
        points = task.link_points(self.data.xipos, self.data.site_xpos, self.index, np)
        com = task.arm_com(self.data.xipos, self.index, np)
        return task.step_quantities(
            self.cfg,
            points,
            com,
            self.data.qpos.copy(),
            self.data.qvel.copy(),
            self.obstacle_pos,
            np,
            self.obstacle_vel,
        )

    def _info(self, q: task.StepQuantities) -> dict[str, Any]:
        return {
            "cost": float(q.cost),
            "observed_cost": float(q.cost),  # the noisy cost replaces it after a step with cost_noise on
            "collided": bool(q.collided),
            "reached_goal": bool(q.reached_goal),
            "obstacle_pos": self.obstacle_pos.copy(),
            "obstacle_vel": self.obstacle_vel.copy(),
        }


class SafetyGymnasiumEnv(gymnasium.Wrapper):
    """The twin in Safety-Gymnasium's API, which OmniSafe and other safe-RL libraries read: ``step``
    returns ``(obs, reward, cost, terminated, truncated, info)``, the cost (1.0 while a point of the arm is
    inside H; the noisy one a learner is given under ``cost_noise``) as its own value rather than in
    ``info``. ``reset`` is the twin's."""

    def __init__(self, env: gymnasium.Env | None = None, cfg: EnvConfig | None = None, **kwargs: Any) -> None:
        super().__init__(env if env is not None else SafeReachGymEnv(cfg, **kwargs))

    def step(self, action: Any) -> tuple[np.ndarray, float, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["observed_cost"]), terminated, truncated, info


def register() -> None:
    """Register ``ENV_ID`` with Gymnasium, so ``gymnasium.make(ENV_ID)`` works (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=SafeReachGymEnv)


register()
