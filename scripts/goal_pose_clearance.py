"""How close the orbit's and the figure of eight's paths come to the arm at its goal pose.

    python scripts/goal_pose_clearance.py RUN [--seed 0]

Runs RUN's deterministic policy in the MuJoCo-C twin on RUN's own task until an episode ends at the goal,
takes the arm's points of L there, and sweeps each path past them: one period of the obstacle's motion
under the generalisation evaluation's ``orbit`` and ``figure_eight`` variants, stepped by the env's own
motion (``relabel.obstacle_path``). Prints, per path, the smallest distance from the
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
from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv
from mjx_safe_sac.evaluation.evaluate import read_config
from mjx_safe_sac.evaluation.generalisation import variant_env
from mjx_safe_sac.training.relabel import obstacle_path


def goal_points(run: Path, seed: int) -> tuple[np.ndarray, EnvConfig]:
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


def paths(cfg: EnvConfig) -> dict[str, np.ndarray]:
    """Each variant's obstacle centre over one period of its motion, as the evaluation runs it."""
    return {name: np.asarray(obstacle_path(variant_env(cfg, name))) for name in ("orbit", "figure_eight")}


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
