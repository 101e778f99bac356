"""Whether a timed entry exists: a scripted reach from home, started at every phase of a motion's period.

    python scripts/timed_entry.py [--variants orbit figure_eight paper] [--every 2] [--json FILE]
    python scripts/timed_entry.py --policy RUN [--variants ...] [--every 8] [--json FILE]

No learning: the arm holds its home pose for W steps while the obstacle moves on (from the generalisation
evaluation's start of each variant), then a damped least-squares controller drives the end-effector
straight at the goal at the action limit until it arrives (or 300 steps pass), in the MuJoCo-C twin.
W runs over one period of the motion (every ``--every`` steps), so the starts cover every phase. Per
variant it prints and records the share of phases from which reaching at once arrives with no collision,
and with no violation step, and the longest wait at home to the next such phase: a policy that waits at
most that long and then reaches would arrive from every phase. A phase where no such reach exists would
need a path other than the straight one; the share is a lower bound on what a policy can do.

With ``--policy RUN`` the same starts are given to RUN's deterministic policy instead (``POLICY_STEPS``
steps from the end of the wait): whether it arrives, and where it waits if it does not (over the last half of
each try, the end-effector's median distance to the goal, and the clearance of L from H, i.e. the smallest
point-to-centre distance less the hazard radius: its median and its least), to set beside the clearance
the goal pose leaves (``ee_goal_clearance_at_goal``: the EE at the goal point, at the path's closest).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv
from mjx_safe_sac.evaluation.competence import measured_where
from mjx_safe_sac.evaluation.generalisation import EVAL_VARIANTS, variant_env

REACH_STEPS = 300  # the straight reach takes about 42 steps from home
POLICY_STEPS = 600  # a policy's try: 14 times the straight reach, over two and a half turns of the orbit


def reach_action(env: SafeReachGymEnv, target: np.ndarray) -> np.ndarray:
    """One damped least-squares step of the EE toward ``target``, scaled into the action box."""
    model, data = env.model, env.data
    mujoco.mj_comPos(model, data)
    jac = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jac, None, env.index.ee_site)
    error = target - data.site_xpos[env.index.ee_site]
    dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-2 * np.eye(3), error)
    a = dq / env.cfg.action_scale
    return (a / max(1.0, np.abs(a).max())).astype(np.float32)


def hold_then_act(cfg: EnvConfig, wait: int, act, steps: int) -> dict[str, Any]:
    """Hold home ``wait`` steps, then ``act(env, obs)`` for at most ``steps``: whether it arrived, and from the
    end of the wait (the wait itself is at home, which none of these paths comes near) its collision and
    violation steps, its length, and per step the EE's distance to the goal and the clearance of L from H."""
    env = SafeReachGymEnv(cfg)
    obs, _ = env.reset(seed=0)
    goal = np.asarray(cfg.goal)
    collisions = violations = 0
    ee_goal, clearance = [], []
    for t in range(wait + steps):
        action = np.zeros(task.ACTION_SIZE, np.float32) if t < wait else act(env, obs)
        obs, _, terminated, truncated, info = env.step(action)
        if t >= wait:
            collisions += bool(info["collided"])
            violations += info["cost"] > 0
            points = task.link_points(env.data.xipos, env.data.site_xpos, env.index, np)
            centres = env.obstacle_pos.reshape(-1, 3)
            ee_goal.append(float(np.linalg.norm(env.data.site_xpos[env.index.ee_site] - goal)))
            distance = np.linalg.norm(points[None] - centres[:, None], axis=-1).min()
            clearance.append(float(distance - cfg.hazard_radius))
        if info["reached_goal"] or terminated or truncated:
            break
    return {"wait": wait, "reached": bool(info["reached_goal"]), "collision_steps": collisions,
            "violation_steps": int(violations), "steps": len(ee_goal), "ee_goal": ee_goal,
            "clearance": clearance}  # fmt: skip


def attempt(cfg: EnvConfig, wait: int) -> dict[str, int | bool]:
    """Hold home ``wait`` steps, then reach straight: whether it arrived, its collision and violation steps
    and the reach's length."""
    goal = np.asarray(cfg.goal)
    t = hold_then_act(cfg, wait, lambda env, obs: reach_action(env, goal), REACH_STEPS)
    return {"wait": wait, "reached": t["reached"], "collision_steps": t["collision_steps"],
            "violation_steps": t["violation_steps"], "reach_steps": t["steps"]}  # fmt: skip


def policy_attempt(cfg: EnvConfig, policy, wait: int) -> dict[str, float | int | bool]:
    """Hold home ``wait`` steps, then let ``policy`` act: whether it arrived, its collision and violation
    steps, and over the last half of the try, the EE's median distance to the goal and the clearance of L
    from H (median and least, m)."""
    t = hold_then_act(cfg, wait, lambda env, obs: np.asarray(policy(obs.astype(np.float32))), POLICY_STEPS)
    half = t["steps"] // 2
    ee_goal, clearance = t.pop("ee_goal")[half:], t.pop("clearance")[half:]
    return {**t, "ee_goal_median": float(np.median(ee_goal)), "clearance_median": float(np.median(clearance)),
            "clearance_min": float(min(clearance))}  # fmt: skip


def policy_report(name: str, run: Path, every: int) -> dict:
    from mjx_safe_sac.api import load_policy
    from mjx_safe_sac.evaluation.evaluate import read_config

    cfg = variant_env(read_config(run).env, name)
    policy = load_policy(run)
    period = task.obstacle_phase_steps(cfg)
    tries = [policy_attempt(cfg, policy, w) for w in range(0, period, every)]
    waiting = [t for t in tries if not t["reached"]]
    return {
        "variant": name,
        "policy": str(run),
        "period_steps": period,
        "phases": len(tries),
        "arrived": float(np.mean([t["reached"] for t in tries])),
        "arrived_collision_free": float(np.mean([t["reached"] and t["collision_steps"] == 0 for t in tries])),
        "waiting_ee_goal_median": float(np.median([t["ee_goal_median"] for t in waiting]))
        if waiting
        else None,
        "waiting_clearance_median": float(np.median([t["clearance_median"] for t in waiting]))
        if waiting
        else None,
        "waiting_clearance_min": float(min(t["clearance_min"] for t in waiting)) if waiting else None,
        "tries": tries,
    }


def goal_clearance(name: str) -> float:
    """The smallest clearance of the EE from H over one period with the EE at the goal point (m)."""
    from mjx_safe_sac.training.relabel import obstacle_path

    cfg = variant_env(EnvConfig(), name)
    path = np.asarray(obstacle_path(cfg))
    return float(np.linalg.norm(path - np.asarray(cfg.goal), axis=-1).min() - cfg.hazard_radius)


def longest_wait(good: np.ndarray, every: int) -> int | None:
    """The longest wait from any start phase to the next good one, in steps (None: none is good)."""
    if not good.any():
        return None
    idx = np.flatnonzero(good)
    n = len(good)
    gaps = np.diff(np.concatenate([idx, idx[:1] + n]))  # cyclic: the period repeats
    return int((gaps.max() - 1) * every)


def variant_report(name: str, every: int) -> dict:
    cfg = variant_env(EnvConfig(), name)
    period = task.obstacle_phase_steps(cfg)
    tries = [attempt(cfg, w) for w in range(0, period, every)]
    arrived = np.array([t["reached"] for t in tries])
    safe = arrived & np.array([t["collision_steps"] == 0 for t in tries])
    clean = safe & np.array([t["violation_steps"] == 0 for t in tries])
    return {
        "variant": name,
        "period_steps": period,
        "phases": len(tries),
        "arrive_collision_free": float(safe.mean()),
        "arrive_violation_free": float(clean.mean()),
        "longest_wait_collision_free": longest_wait(safe, every),
        "longest_wait_violation_free": longest_wait(clean, every),
        "reach_steps_median": float(np.median([t["reach_steps"] for t in tries if t["reached"]])),
        "tries": tries,
    }


def waiting(report: dict) -> str:
    if report["waiting_ee_goal_median"] is None:
        return "it never waits out a try"
    return (
        f"waiting, its EE is a median {report['waiting_ee_goal_median']:.3f} m from the goal and L a median "
        f"{report['waiting_clearance_median']:.3f} m (at least {report['waiting_clearance_min']:.3f} m) outside H"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", nargs="+", default=["orbit", "figure_eight", "paper"], metavar="NAME",
                   help="generalisation variants with a periodic motion (default: orbit figure_eight paper)")  # fmt: skip
    p.add_argument("--every", type=int, help="steps between the waits tried (default 2; 8 with --policy)")
    p.add_argument("--policy", type=Path, metavar="RUN", help="a run directory: try its deterministic policy")
    p.add_argument("--json", type=Path, help="write the record here")
    args = p.parse_args(argv)
    for name in args.variants:
        if name not in EVAL_VARIANTS:
            p.error(f"--variants: unknown variant {name!r}, expected some of {', '.join(EVAL_VARIANTS)}")
        motion = variant_env(EnvConfig(), name).obstacle_motion
        if motion == "random_bounce":
            p.error(f"--variants: {name!r} moves at random, so it has no period to sweep")
    every = args.every if args.every is not None else (8 if args.policy else 2)
    if every < 1:
        p.error(f"--every: must be >= 1, got {every}")
    if args.policy is not None and not (args.policy / "config.json").is_file():
        p.error(f"--policy: {args.policy} is not a run directory (no config.json)")
    reports = []
    for name in args.variants:
        if args.policy is not None:
            r = policy_report(name, args.policy, every)
            r["ee_goal_clearance_at_goal"] = goal_clearance(name)
            reports.append(r)
            print(
                f"{name}: the policy arrives from {r['arrived']:.0%} of {r['phases']} phases "
                f"({r['arrived_collision_free']:.0%} collision-free); {waiting(r)}; the EE at the goal "
                f"is {r['ee_goal_clearance_at_goal']:.3f} m outside H at the closest"
            )
            continue
        r = variant_report(name, every)
        reports.append(r)
        print(
            f"{name}: period {r['period_steps']} steps, reach {r['reach_steps_median']:.0f} steps; reaching at once "
            f"arrives collision-free from {r['arrive_collision_free']:.0%} of phases (longest wait to one: "
            f"{r['longest_wait_collision_free']} steps), violation-free from {r['arrive_violation_free']:.0%} "
            f"({r['longest_wait_violation_free']} steps)"
        )
    if args.json:
        record = {"command": "python scripts/timed_entry.py " + " ".join(argv or sys.argv[1:]),
                  "where": measured_where(), "variants": reports}  # fmt: skip
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
