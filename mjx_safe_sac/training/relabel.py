"""Counterfactual obstacle phases for the learner's batches (beyond the paper).

The obstacle never touches the arm (the model has no contacts) and moves on a path that ignores it, so a
stored transition's arm part (observation of the arm, action, next arm state, reward) is as valid with the
obstacle anywhere else on that path. What depends on the obstacle is the observation's obstacle block
(centre, surface and hazard distances), the cost and the collision ending, and all three are exact
functions of the observation's link points and the obstacle's centre (``task.step_quantities``). So a share
of every batch can be given other obstacle phases, drawn uniformly from one period of the path, with
those quantities recomputed.

Why: with every env's obstacle at the same place (``obstacle_phase="start"``, lock step), the replay holds
the obstacle at a phase only as often as the vector step passes it, the same for 64 envs as for 4,096;
the first time the obstacle comes back through the goal region the learner has no data of it there. The
relabelled rows carry the obstacle everywhere on its path from the first update. Lambda still steps on
the real rows only (``SACConfig.lambda_batch_rows``): the relabelled cost rate is of the arm's states
under phases the policy did not face, not the rate the constraint bounds.

Random motion (``random_bounce``) has no path: its relabelled rows get an obstacle near the row's own arm
(``encounters``), where the replay holds few, at a leg's random velocity.

Which rows: ``SACConfig.obstacle_relabel_fraction`` of every batch (the last uniform rows, before any
cost-balanced ones; ``train.make_trainer`` picks them). A relabelled row's terminal is the env's, a
collision with the moved obstacle or the goal; with ``obstacle_relabel_collision_terminal`` off the
obstacle is a ghost: a counterfactual collision counts as cost and the episode goes on. Its measured
effect is in RESULTS.md ("Counterfactual obstacle phases at 1,024 envs").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_safe_sac.agents.batch import Transition
from mjx_safe_sac.config import Config, EnvConfig
from mjx_safe_sac.envs import geometry, task


def obstacle_path(cfg: EnvConfig) -> jax.Array:
    """The obstacle's centre over one period of its motion from the start: (T + 1, 3) with T =
    ``task.obstacle_phase_steps(cfg)``; row t is where the env's obstacle is after t steps (computed with
    the env's own step, so a lock-step run's obstacle at vector step t <= T is row t exactly)."""
    steps = task.obstacle_phase_steps(cfg)
    low = jnp.asarray(cfg.obstacle_low, dtype=jnp.float32)
    high = jnp.asarray(cfg.obstacle_high, dtype=jnp.float32)

    def one(carry: tuple[jax.Array, jax.Array], _: None) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        pos, vel = task.move_obstacle(cfg, *carry, low, high, jnp)
        return (pos, vel), pos

    start = jnp.asarray(cfg.obstacle_start, dtype=jnp.float32)
    velocity = jnp.asarray(cfg.obstacle_velocity, dtype=jnp.float32)
    _, moved = jax.jit(lambda p, v: jax.lax.scan(one, (p, v), None, length=steps))(start, velocity)
    return jnp.concatenate([start[None], moved], axis=0)


def with_obstacle(cfg: EnvConfig, obs: jax.Array, centre: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``obs`` (B, 48) with the obstacle at ``centre`` (B, 3): (the observation, each point of L's distance
    to the centre (B, 6)). The arm's numbers are kept; the obstacle block is recomputed as the env does."""
    layout = task.OBS_LAYOUT
    points = obs[:, layout["link_points"]].reshape(-1, task.NUM_LINK_POINTS, 3)
    dist = geometry.centre_distance(points, centre[:, None, :], jnp)
    obs = obs.at[:, layout["obstacle_pos"]].set(centre)
    obs = obs.at[:, layout["obstacle_surface_distance"]].set(jnp.maximum(dist - cfg.obstacle_radius, 0.0))
    obs = obs.at[:, layout["hazard_surface_distance"]].set(jnp.maximum(dist - cfg.hazard_radius, 0.0))
    return obs, dist


def relabel_with(
    cfg: Config,
    batch: Transition,
    centre: jax.Array,
    next_centre: jax.Array,
    velocity: jax.Array | None = None,
) -> Transition:
    """``batch`` (B rows) with row i's obstacle at ``centre[i]`` in its observation and ``next_centre[i]``
    in its next observation (``velocity[i]``, m per step, in both where the observation has it); cost (per
    link under per_link_lambda) and terminal follow. The terminal is the env's, a collision with the new
    obstacle or the goal (which no obstacle moves), or the goal only with
    ``obstacle_relabel_collision_terminal`` off (a collision then counts as cost only)."""
    env = cfg.env
    obs, _ = with_obstacle(env, batch.obs, centre)
    next_obs, dist = with_obstacle(env, batch.next_obs, next_centre)
    if env.observe_obstacle_velocity:
        columns = task.velocity_slice(1, 0)
        obs = obs.at[:, columns].set(velocity / env.control_dt)
        next_obs = next_obs.at[:, columns].set(velocity / env.control_dt)
    inside_hazard = dist < env.hazard_radius  # (B, 6)
    cost = inside_hazard.astype(jnp.float32)
    cost = cost if cfg.sac.per_link_lambda else jnp.max(cost, axis=-1)
    collided = jnp.any(dist < env.obstacle_radius, axis=-1) & cfg.sac.obstacle_relabel_collision_terminal
    flange = next_obs[:, task.OBS_LAYOUT["link_points"]][:, -3:]
    goal_dist = jnp.linalg.norm(flange - jnp.asarray(env.goal, dtype=jnp.float32), axis=-1)
    reached = jnp.abs(goal_dist - env.goal_shell_radius) < env.goal_tolerance
    return batch._replace(
        obs=obs, cost=cost, next_obs=next_obs, terminal=(collided | reached).astype(jnp.float32)
    )


def relabel_at(cfg: Config, path: jax.Array, batch: Transition, phase: jax.Array) -> Transition:
    """``batch`` (B rows) with row i's obstacle at phase ``phase[i]`` of ``path`` in its observation and
    ``phase[i] + 1`` in its next observation (``relabel_with``)."""
    return relabel_with(cfg, batch, path[phase], path[phase + 1])


def encounters(cfg: Config, batch: Transition, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Random motion's counterfactual obstacles for ``batch``'s rows: (centre, velocity), (B, 3) each.

    A random_bounce obstacle can be anywhere in its box, heading anywhere, so a uniform draw from the
    box would put it far from the arm in almost every row. Each row's obstacle is placed instead within
    ``obstacle_relabel_radius`` of one of its own points of L (a point drawn uniformly, then a direction
    uniform on the sphere and a distance uniform in [0, radius]), inside the box, with a velocity as the
    env draws a leg's (direction uniform on the sphere, speed uniform in the speed range): encounters,
    which the replay holds rarely, in every batch."""
    env = cfg.env
    n = batch.obs.shape[0]
    k_point, k_dir, k_dist, k_vdir, k_speed = jax.random.split(key, 5)
    points = batch.obs[:, task.OBS_LAYOUT["link_points"]].reshape(n, task.NUM_LINK_POINTS, 3)
    which = jax.random.randint(k_point, (n,), 0, task.NUM_LINK_POINTS)
    anchor = jnp.take_along_axis(points, which[:, None, None], axis=1)[:, 0]
    radius = cfg.sac.obstacle_relabel_radius * jax.random.uniform(k_dist, (n, 1))
    centre = anchor + radius * _unit(k_dir, n)
    centre = jnp.clip(centre, jnp.asarray(env.obstacle_low), jnp.asarray(env.obstacle_high))
    lo, hi = env.obstacle_speed_bounds
    speed = jax.random.uniform(k_speed, (n, 1), minval=lo, maxval=hi)
    return centre, speed * _unit(k_vdir, n)


def _unit(key: jax.Array, n: int) -> jax.Array:
    normal = jax.random.normal(key, (n, 3))
    return normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)


def relabel_rows(
    cfg: Config, path: jax.Array | None, batch: Transition, key: jax.Array, start: int, stop: int
) -> Transition:
    """``batch`` with rows ``start:stop`` relabelled: at phases drawn uniformly from the path's period, or
    under random motion (``path`` None) at ``encounters`` moved one step by their velocity (no wall is
    within reach of the arm); the other rows are untouched."""
    rows = jax.tree.map(lambda x: x[start:stop], batch)
    if path is None:
        centre, velocity = encounters(cfg, rows, key)
        rows = relabel_with(cfg, rows, centre, centre + velocity, velocity)
    else:
        phase = jax.random.randint(key, (stop - start,), 0, path.shape[0] - 1)
        rows = relabel_at(cfg, path, rows, phase)
    return jax.tree.map(lambda whole, part: whole.at[start:stop].set(part), batch, rows)
