"""How close the orbit's and the figure of eight's paths come to the arm at its goal pose.

    python scripts/goal_pose_clearance.py RUN [--seed 0]

Runs RUN's deterministic policy in the MuJoCo-C twin on RUN's own task until an episode ends at the goal,
takes the arm's points of L there, and sweeps each path past them: 720 positions per circle, a horizontal
circle of ``orbit_radius`` about ``orbit_centre`` for the orbit, two such circles either side of it along x,
touching there, for the figure of eight (docs/task.md). Prints, per path, the smallest distance from the
obstacle's centre to a point of L (a collision is < ``obstacle_radius``) and the share of the path along
which every point is outside H: the window in which an arm can arrive at the goal without a violation.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.api import load_policy
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv
from mjx_safe_sac.evaluation.evaluate import read_config

POSITIONS = 720


def goal_points(run: Path, seed: int) -> tuple[np.ndarray, object]:
    """The points of L when an episode of RUN's policy first ends at the goal (within 20 episodes)."""
    cfg = read_config(run).env
    policy = load_policy(run)
    env = SafeReachGymEnv(cfg)
    obs, _ = env.reset(seed=seed)
    for _ in range(20 * cfg.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(np.asarray(policy(obs.astype(np.float32))))
        if info["reached_goal"]:
            return task.link_points(env.data.xipos, env.data.site_xpos, env.index, np), cfg
        if terminated or truncated:
            obs, _ = env.reset()
    raise SystemExit(f"{run}: the policy reached no goal in 20 episodes")


def paths(cfg: object) -> dict[str, np.ndarray]:
    centre = np.asarray(cfg.orbit_centre)  # the orbit's centre, where the figure of eight's circles touch
    r = cfg.orbit_radius
    th = np.linspace(0.0, 2.0 * np.pi, POSITIONS, endpoint=False)
    circle = np.stack([r * np.cos(th), r * np.sin(th), np.zeros_like(th)], axis=1)
    east, west = circle + [r, 0.0, 0.0], circle - [r, 0.0, 0.0]
    return {"orbit": centre + circle, "figure_eight": centre + np.concatenate([east, west])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a run directory (config.json, params.msgpack)")
    p.add_argument("--seed", type=int, default=0, help="the twin's reset seed")
    args = p.parse_args(argv)
    if not (args.run / "config.json").is_file():
        p.error(f"{args.run}: not a run directory (no config.json)")
    points, cfg = goal_points(args.run, args.seed)
    for name, path in paths(cfg).items():
        d = np.linalg.norm(path[:, None, :] - points[None, :, :], axis=-1).min(axis=1)
        print(
            f"{name}: closest {d.min():.3f} m (O {cfg.obstacle_radius} m); every point outside H "
            f"({cfg.hazard_radius} m) along {np.mean(d > cfg.hazard_radius):.0%} of the path"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
