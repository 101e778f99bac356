"""The task's per-step quantities (observation, reward, cost, events), shared by both environments.

Written once against an array module ``xp`` (numpy or jax.numpy) so the MJX environment and the
MuJoCo-C Gymnasium environment cannot drift apart in what they compute from the same arm and obstacle.
The kinematics that feed these functions are what the two environments compute independently.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_safe_sac.config import NUM_LINK_POINTS, EnvConfig
from mjx_safe_sac.envs import geometry

OBS_SIZE = 48
ACTION_SIZE = 6

# Bodies whose centres of mass are points of L (SPEC: the moving links after the shoulder-pan link).
LINK_BODIES = ("upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
EE_SITE = "ee"
ARM_ROOT = "base"

# Slices of the 48-number observation, in the original code's order.
OBS_LAYOUT = {
    "arm_com": slice(0, 3),
    "qvel": slice(3, 9),
    "qpos": slice(9, 15),
    "obstacle_pos": slice(15, 18),
    "obstacle_surface_distance": slice(18, 24),
    "link_points": slice(24, 42),
    "hazard_surface_distance": slice(42, 48),
}
# With K > 1 obstacles the observation is the 48 numbers above for obstacle 0, then one block of 15 per
# further obstacle k = 1 .. K-1, in this order (offsets within the block): so a K = 1 policy's inputs keep
# their meaning and obstacle k's numbers sit at OBS_SIZE + OBSTACLE_BLOCK * (k - 1) onwards.
OBSTACLE_BLOCK_LAYOUT = {
    "obstacle_pos": slice(0, 3),
    "obstacle_surface_distance": slice(3, 9),
    "hazard_surface_distance": slice(9, 15),
}
OBSTACLE_BLOCK = 15
# With ``observe_obstacle_velocity`` (an extension: the paper's observation has none) each obstacle's
# velocity, in m/s, follows everything above: obstacle k's at observation_size(K) + 3 k. At the end, so
# every other number keeps its column.
VELOCITY_BLOCK = 3


def observation_size(num_obstacles: int, velocity: bool = False) -> int:
    """Length of the observation with ``num_obstacles`` obstacles: 48 + 15 (K - 1), plus 3 K with the
    obstacles' velocities (``velocity``)."""
    return OBS_SIZE + OBSTACLE_BLOCK * (num_obstacles - 1) + VELOCITY_BLOCK * num_obstacles * bool(velocity)


def env_observation_size(cfg: EnvConfig) -> int:
    """Length of the observation of an env of ``cfg``."""
    return observation_size(cfg.num_obstacles, cfg.observe_obstacle_velocity)


def velocity_slice(num_obstacles: int, k: int) -> slice:
    """Where obstacle ``k``'s velocity sits in an observation with velocities."""
    if not 0 <= k < num_obstacles:
        raise ValueError(f"obstacle {k} out of range for {num_obstacles} obstacles")
    start = observation_size(num_obstacles) + VELOCITY_BLOCK * k
    return slice(start, start + VELOCITY_BLOCK)


def obstacle_slices(num_obstacles: int, k: int) -> dict[str, slice]:
    """Where obstacle ``k``'s position, surface distances and hazard distances sit in the observation."""
    if k == 0:
        return {name: OBS_LAYOUT[name] for name in OBSTACLE_BLOCK_LAYOUT}
    if not 0 < k < num_obstacles:
        raise ValueError(f"obstacle {k} out of range for {num_obstacles} obstacles")
    start = OBS_SIZE + OBSTACLE_BLOCK * (k - 1)
    return {name: slice(start + s.start, start + s.stop) for name, s in OBSTACLE_BLOCK_LAYOUT.items()}


def observation_columns(num_obstacles: int, name: str) -> np.ndarray:
    """The observation's columns holding ``name`` (a key of OBSTACLE_BLOCK_LAYOUT) of every obstacle, in
    obstacle order: e.g. all surface distances, (6 K,)."""
    spans = [obstacle_slices(num_obstacles, k)[name] for k in range(num_obstacles)]
    return np.concatenate([np.arange(s.start, s.stop) for s in spans])


def obstacle_list(obstacle_pos: Any) -> list[Any]:
    """The obstacles' centres one by one: a (3,) state is one obstacle (K = 1, the state's shape as it has
    always been), a (K, 3) state K of them."""
    if obstacle_pos.ndim == 1:
        return [obstacle_pos]
    return [obstacle_pos[k] for k in range(obstacle_pos.shape[0])]


def stack_obstacles(cfg: EnvConfig, value: Any, xp: Any) -> Any:
    """One obstacle's (3,) value as the state holds it: itself for K = 1, K copies (K, 3) otherwise."""
    value = xp.asarray(value)
    if cfg.num_obstacles == 1:
        return value
    return xp.tile(value[None], (cfg.num_obstacles, 1))


class ModelIndex(NamedTuple):
    """Indices into the MuJoCo model that the task reads."""

    link_bodies: np.ndarray  # (5,) body ids of the link points
    ee_site: int
    arm_bodies: np.ndarray  # body ids of the arm (the base's subtree), for the arm's centre of mass
    arm_masses: np.ndarray  # (n,) their masses
    goal_mocap: int
    obstacle_mocap: int


def model_index(model: mujoco.MjModel) -> ModelIndex:
    """Look up the bodies and sites the task uses, with a clear error if the model lacks one."""

    def body(name: str) -> int:
        idx = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if idx < 0:
            raise ValueError(f"model has no body named {name!r}")
        return idx

    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
    if site < 0:
        raise ValueError(f"model has no site named {EE_SITE!r}")
    if model.nq != ACTION_SIZE:
        raise ValueError(f"model has {model.nq} joint coordinates, the task needs {ACTION_SIZE}")
    root = body(ARM_ROOT)
    # The base's subtree: a body belongs to it when following parents reaches the base.
    arm = [b for b in range(model.nbody) if _has_ancestor(model, b, root)]
    return ModelIndex(
        link_bodies=np.array([body(n) for n in LINK_BODIES]),
        ee_site=site,
        arm_bodies=np.array(arm),
        arm_masses=np.asarray(model.body_mass[arm], dtype=np.float64),
        goal_mocap=int(model.body_mocapid[body("goal")]),
        obstacle_mocap=int(model.body_mocapid[body("obstacle")]),
    )


def _has_ancestor(model: mujoco.MjModel, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = int(model.body_parentid[b])
    return b == root


class StepQuantities(NamedTuple):
    obs: Any  # (observation_size(K),): 48 for one obstacle
    reward: Any  # ()
    cost: Any  # () 1.0 if any point of L is inside the H of any obstacle
    collided: Any  # () bool, any point of L inside any O
    reached_goal: Any  # () bool, EE within goal_tolerance of the goal


def link_points(xipos: Any, site_xpos: Any, index: ModelIndex, xp: Any) -> Any:
    """The 6 points of L: the link bodies' centres of mass, then the EE: shape (6, 3)."""
    return xp.concatenate([xipos[index.link_bodies], site_xpos[index.ee_site][None]], axis=0)


def arm_com(xipos: Any, index: ModelIndex, xp: Any) -> Any:
    """Mass-weighted centre of the arm's bodies: shape (3,)."""
    masses = xp.asarray(index.arm_masses, dtype=xipos.dtype)
    return masses @ xipos[index.arm_bodies] / masses.sum()


def step_quantities(
    cfg: EnvConfig,
    points: Any,
    com: Any,
    qpos: Any,
    qvel: Any,
    obstacle_pos: Any,
    xp: Any,
    obstacle_vel: Any = None,
) -> StepQuantities:
    """Observation, reward (Eq. 6), indicator cost (Eq. 7) and the episode-ending events.

    ``obstacle_pos`` is (3,) for one obstacle, (K, 3) for K; each obstacle's distances are computed as the
    single obstacle's are (a loop over K, not a broadcast), so K = 1 is today's arithmetic exactly.
    ``obstacle_vel`` (the same shape, m per step: the state's velocity, the next step's displacement) is
    read only with ``cfg.observe_obstacle_velocity``, which appends it in m/s."""
    centres = obstacle_list(obstacle_pos)
    dists = [geometry.centre_distance(points, c, xp) for c in centres]  # K x (6,)
    obstacle_gaps = [xp.maximum(d - cfg.obstacle_radius, 0.0) for d in dists]
    hazard_gaps = [xp.maximum(d - cfg.hazard_radius, 0.0) for d in dists]
    blocks = [com, qvel, qpos, centres[0], obstacle_gaps[0], points.reshape(-1), hazard_gaps[0]]
    for k in range(1, len(centres)):  # the further obstacles' blocks (OBSTACLE_BLOCK_LAYOUT)
        blocks += [centres[k], obstacle_gaps[k], hazard_gaps[k]]
    if cfg.observe_obstacle_velocity:
        if obstacle_vel is None:
            raise ValueError("observe_obstacle_velocity needs the obstacles' velocity")
        blocks += [v / cfg.control_dt for v in obstacle_list(xp.asarray(obstacle_vel, dtype=points.dtype))]
    obs = xp.concatenate(blocks, axis=0)
    centre_dist = xp.concatenate(dists, axis=0)  # (6 K,) every point to every obstacle
    goal_dist = xp.linalg.norm(points[-1] - xp.asarray(cfg.goal, dtype=points.dtype))
    # Within goal_tolerance of the goal (shell radius 0), or of a sphere around it (the original's mesh).
    goal_gap = xp.abs(goal_dist - cfg.goal_shell_radius)
    reached = goal_gap < cfg.goal_tolerance
    reward = -goal_dist
    if cfg.goal_bonus:  # off by default: the paper's arithmetic exactly
        reward = reward + xp.asarray(cfg.goal_bonus, dtype=points.dtype) * reached
    return StepQuantities(
        obs=obs,
        reward=reward,
        cost=xp.any(centre_dist < cfg.hazard_radius).astype(points.dtype),
        collided=xp.any(centre_dist < cfg.obstacle_radius),
        reached_goal=reached,
    )


class StepDraws(NamedTuple):
    """One step's random numbers for the random parts of the task (random_bounce, cost noise), drawn in JAX
    from the env's key. Both environments use these same numbers: the Gymnasium twin calls ``next_draws``
    on the host with the key it keeps, so a test can step the two side by side."""

    direction: Any  # (3,) unit vector, uniform on the sphere (a normalised standard normal); (K, 3) for K
    speed: Any  # () uniform in cfg.obstacle_speed_bounds; (K,) for K obstacles
    flip: Any  # () bool, True with probability cfg.cost_flip_prob (one per step, whatever K)
    distance_noise: Any  # (NUM_LINK_POINTS,) N(0, cost_distance_sigma^2) metres; (K, NUM_LINK_POINTS) for K
    # random_bounce with obstacle_aim_prob > 0 (else False and zeros, drawing nothing): whether a leg drawn
    # this step heads for aim_point, a point uniform in the ball of obstacle_aim_radius around the goal.
    aim: Any = False  # () bool; (K,) for K
    aim_point: Any = 0.0  # (3,); (K, 3) for K


def needs_key(cfg: EnvConfig) -> bool:
    """Whether the env carries a PRNG key in its state (only then: the default state is unchanged)."""
    return cfg.obstacle_motion == "random_bounce" or cfg.cost_noise != "none"


def stream_key(key: jax.Array) -> jax.Array:
    """The env's own stream from its reset key. Folded in, not split, so the reset key's other use (the
    random phase's step count) draws what it draws without noise, and cost noise leaves the obstacle alone."""
    return jax.random.fold_in(key, 1)


def next_draws(cfg: EnvConfig, key: jax.Array) -> tuple[jax.Array, StepDraws]:
    """Split the env's key once: (the key to carry on, this step's draws). Every step draws all of them,
    used or not, so the stream never depends on whether a wall was hit."""
    key, k_step = jax.random.split(key)
    k_dir, k_speed, k_flip, k_dist = jax.random.split(k_step, 4)
    flip = jax.random.bernoulli(k_flip, cfg.cost_flip_prob)
    # The aim's numbers come from a key folded out of the step's, so configs without it draw what they drew.
    aims = cfg.obstacle_aim_prob > 0
    k_aim = jax.random.fold_in(k_step, 4) if aims else None
    if cfg.num_obstacles == 1:  # the one obstacle draws from the keys themselves, as it always has
        aim, point = _aim(cfg, k_aim) if aims else (False, 0.0)
        return key, StepDraws(_direction(k_dir), _speed(cfg, k_speed), flip, _noise(cfg, k_dist), aim, point)
    # K obstacles: each its own key, split from the step's, so obstacle k's numbers are its own.
    k = cfg.num_obstacles
    aim, point = jax.vmap(lambda kk: _aim(cfg, kk))(jax.random.split(k_aim, k)) if aims else (False, 0.0)
    return key, StepDraws(
        direction=jax.vmap(_direction)(jax.random.split(k_dir, k)),
        speed=jax.vmap(lambda kk: _speed(cfg, kk))(jax.random.split(k_speed, k)),
        flip=flip,
        distance_noise=jax.vmap(lambda kk: _noise(cfg, kk))(jax.random.split(k_dist, k)),
        aim=aim,
        aim_point=point,
    )


def _aim(cfg: EnvConfig, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Whether a leg drawn now is aimed, and its point: uniform in the ball of obstacle_aim_radius around
    the goal (a uniform direction times the radius times a uniform number's cube root)."""
    k_coin, k_dir, k_r = jax.random.split(key, 3)
    aim = jax.random.bernoulli(k_coin, cfg.obstacle_aim_prob)
    r = cfg.obstacle_aim_radius * jax.random.uniform(k_r, (), dtype=jnp.float32) ** (1.0 / 3.0)
    return aim, jnp.asarray(cfg.goal, dtype=jnp.float32) + r * _direction(k_dir)


def _direction(key: jax.Array) -> jax.Array:
    normal = jax.random.normal(key, (3,), dtype=jnp.float32)
    norm = jnp.linalg.norm(normal)
    return jnp.where(norm > 0, normal / jnp.where(norm > 0, norm, 1.0), jnp.array([1.0, 0.0, 0.0]))


def _speed(cfg: EnvConfig, key: jax.Array) -> jax.Array:
    lo, hi = cfg.obstacle_speed_bounds
    if hi > lo:
        return jax.random.uniform(key, (), dtype=jnp.float32, minval=lo, maxval=hi)
    return jnp.float32(lo)


def _noise(cfg: EnvConfig, key: jax.Array) -> jax.Array:
    return cfg.cost_distance_sigma * jax.random.normal(key, (NUM_LINK_POINTS,), dtype=jnp.float32)


def initial_velocity(cfg: EnvConfig, draws: StepDraws | None, xp: Any) -> Any:
    """The obstacles' velocity at the start: the configured one (each obstacle's, K > 1), or random_bounce's
    first draw (each obstacle its own)."""
    if cfg.obstacle_motion == "random_bounce":
        return xp.asarray(draws.speed)[..., None] * xp.asarray(draws.direction)
    return stack_obstacles(cfg, cfg.obstacle_velocity, xp)


def path_velocity(cfg: EnvConfig, pos: Any, xp: Any) -> Any:
    """The orbit's and figure-eight's velocity at ``pos`` as their step reports it (the displacement of one
    step from there): what the state holds at the start, so the velocity observation is the path's there
    too, not ``obstacle_direction``'s."""
    moved, _ = move_obstacle(cfg, pos, pos, pos, pos, xp)  # these motions read only the position
    return moved - pos


def move_obstacle(
    cfg: EnvConfig, pos: Any, vel: Any, low: Any, high: Any, xp: Any, draws: StepDraws | None = None
) -> tuple[Any, Any]:
    """One step of the obstacle's motion (``cfg.obstacle_motion``): (position, velocity) -> the next.
    ``draws`` (this step's) is needed by random_bounce only. Positions and velocities are (3,), or (K, 3)
    for K obstacles: every motion acts on each row on its own."""
    if cfg.obstacle_motion == "orbit":
        return geometry.orbit(
            pos, xp.asarray(cfg.orbit_centre, dtype=pos.dtype), cfg.orbit_angle_per_step, xp
        )
    if cfg.obstacle_motion == "figure_eight":
        return geometry.figure_eight(
            pos, xp.asarray(cfg.orbit_centre, dtype=pos.dtype), cfg.orbit_radius, cfg.orbit_angle_per_step, xp
        )
    if cfg.obstacle_motion == "random_bounce":
        direction = xp.asarray(draws.direction, dtype=pos.dtype)
        speed = xp.asarray(draws.speed, dtype=pos.dtype)
        if cfg.obstacle_aim_prob > 0:  # an aimed leg heads from where the wall was hit to its point
            to_point = xp.asarray(draws.aim_point, dtype=pos.dtype) - (pos + vel)
            norm = xp.linalg.norm(to_point, axis=-1, keepdims=True)
            aimed = to_point / xp.where(norm > 0, norm, 1.0)
            direction = xp.where(xp.asarray(draws.aim)[..., None] & (norm > 0), aimed, direction)
        return geometry.random_bounce(pos, vel, low, high, direction, speed, xp)
    return geometry.bounce(pos, vel, low, high, xp)


def observed_cost(
    cfg: EnvConfig, points: Any, obstacle_pos: Any, cost: Any, draws: StepDraws | None, xp: Any
) -> Any:
    """The cost the learner is told (``cfg.cost_noise``), from the true indicator ``cost`` of this step.
    With K obstacles, distance noise is drawn for every (obstacle, point) pair."""
    if cfg.cost_noise == "flip":
        return xp.where(xp.asarray(draws.flip), 1.0 - cost, cost)
    if cfg.cost_noise == "distance":
        noise = xp.asarray(draws.distance_noise, dtype=points.dtype).reshape(-1)
        dists = [geometry.centre_distance(points, c, xp) for c in obstacle_list(obstacle_pos)]
        noisy = xp.concatenate(dists, axis=0) + noise
        return xp.any(noisy < cfg.hazard_radius).astype(points.dtype)
    return cost


def obstacle_phase_steps(cfg: EnvConfig) -> int:
    """Steps in one full period of the obstacle's motion (for random phases): a whole circle, or one
    back-and-forth along the longest moving axis. random_bounce has no period: twice the box's longest
    side at the middle of its speed range."""
    if cfg.obstacle_motion == "orbit":
        return int(np.ceil(2 * np.pi / cfg.orbit_angle_per_step))
    if cfg.obstacle_motion == "figure_eight":  # both circles
        return int(np.ceil(4 * np.pi / cfg.orbit_angle_per_step))
    spans = np.asarray(cfg.obstacle_high) - np.asarray(cfg.obstacle_low)
    if cfg.obstacle_motion == "random_bounce":
        speed = sum(cfg.obstacle_speed_bounds) / 2
        return int(np.ceil(2 * np.max(spans) / speed)) if speed > 0 else 1
    speeds = np.abs(np.asarray(cfg.obstacle_velocity))
    moving = speeds > 0
    if not moving.any():
        return 1
    return int(np.ceil(np.max(2 * spans[moving] / speeds[moving])))


def start_blocked(cfg: EnvConfig, home_points: Any, obstacle_pos: Any, xp: Any) -> Any:
    """Which obstacles are too near the home pose to start from (``obstacle_start_clearance``): bool, () for
    one obstacle's (3,) centre, (K,) for (K, 3)."""
    reach = cfg.hazard_radius + cfg.obstacle_start_clearance
    dist = xp.linalg.norm(home_points - obstacle_pos[..., None, :], axis=-1)  # (..., 6)
    return xp.min(dist, axis=-1) < reach


def phase_offsets(cfg: EnvConfig) -> np.ndarray:
    """With ``obstacle_phase="start"``: how many steps of its motion obstacle k is advanced from the start,
    (K,) ints. Obstacle k starts k/K of the way along one period (``obstacle_phase_steps``), rounded down,
    so the K obstacles are spread over their common path (for orbit: k/K of the way round the circle,
    within one step). Obstacle 0 (and the single obstacle of K = 1) starts where the paper's does."""
    k = np.arange(cfg.num_obstacles)
    return (k * obstacle_phase_steps(cfg)) // cfg.num_obstacles


def link_costs(cfg: EnvConfig, obs: Any, xp: Any = jnp) -> Any:
    """Each point of L's own indicator cost, 1.0 while it is inside any obstacle's H: shape (..., 6) from
    observations (..., observation_size(K)), for per_link_lambda. The env's ``cost`` is their ``any``.

    Recomputed from the observation's link points and obstacle position (the very numbers step_quantities
    scored) rather than carried in the env state, so the default state and its checkpoints keep their
    shape. Not from the hazard_surface_distance block: that is max(d - R, 0), which is 0 on the shell too,
    where the cost's strict ``d < R`` is 0."""
    points = obs[..., OBS_LAYOUT["link_points"]].reshape(obs.shape[:-1] + (NUM_LINK_POINTS, 3))
    inside = None
    for k in range(cfg.num_obstacles):
        centre = obs[..., None, obstacle_slices(cfg.num_obstacles, k)["obstacle_pos"]]
        inside_k = geometry.centre_distance(points, centre, xp) < cfg.hazard_radius
        inside = inside_k if inside is None else inside | inside_k
    return inside.astype(obs.dtype)
