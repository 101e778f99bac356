"""What the reward critic knows about arriving at the goal: the probe behind docs/results/goal_critic.

``python -m mjx_safe_sac.evaluation.goal_critic RUN_OR_ROOT ... [--checkpoint WHICH] --out DIR``
measures two things on each trained run given (or found under an experiment root), both at random
obstacle phases (``--checkpoint`` as eval.py's: final, best, latest, eval:ENV_STEPS or an iteration):

1. **The deterministic policy's hover.** ``--envs`` episodes of tanh(mean), as the evaluation during
   training runs them: per episode whether it arrived, its length, and the steps it spent within ``--near``
   m of the goal without arriving (the hover). Over the hover steps, how the joints move: the mean
   per-step |dq| of the three arm joints (shoulder pan, shoulder lift, elbow) and of the three wrist joints,
   which turn the flange without carrying it anywhere.
2. **The critic at the sampled policy's own near-goal states.** The sampled policy (what training runs)
   from the same resets; at each of its last ``--back`` states before an arrival, ``--candidates`` uniform
   actions are each stepped once. An action that arrives ends the episode, so its true value is exactly its
   reward: the critic's error there needs no Monte Carlo. Reported: that error (min of the twin critics
   minus the reward, mean and RMS), the critic's gap between arriving and other candidates, and how often
   the critic's top 5% of candidates arrive against the share of all candidates that do. A critic that
   knew the goal would rank the arriving actions first.

It prints a table, one row per run, and with ``--out`` writes ``DIR/goal_critic.json`` (every figure, per
episode and per probed state, and where it was measured) and ``DIR/summary.md`` (the table).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjx_safe_sac.agents.networks import make_networks, sample_action
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.envs import task
from mjx_safe_sac.evaluation import evaluate
from mjx_safe_sac.evaluation.competence import _fmt, measured_where, run_dirs

ARM_JOINTS, WRIST_JOINTS = slice(0, 3), slice(3, 6)
QPOS = task.OBS_LAYOUT["qpos"]
HAZARD_GAP = task.OBS_LAYOUT["hazard_surface_distance"]
FLANGE = slice(task.OBS_LAYOUT["link_points"].stop - 3, task.OBS_LAYOUT["link_points"].stop)
TOP_SHARE = 0.05  # the critic's top candidates, as a share of all
LONG_HOVER = 100  # hover steps that make an episode a long hover (a competent one arrives in 50-100 steps)
SAMPLED_STEPS = 1000  # the sampled policy's first episodes: a competent one arrives within a few hundred


def hover(
    goal_dist: np.ndarray,
    qpos: np.ndarray,
    ends: int,
    arrived: bool,
    near: float,
    hazard_gap: np.ndarray,
    std: np.ndarray,
) -> dict:
    """One deterministic episode's hover, from its per-step arrays up to its end (or the time limit).

    ``goal_dist`` (T,) and ``qpos`` (T, 6) are of the state each step acts from; ``ends`` is the episode's
    length (T if it never ended), ``arrived`` whether it ended at the goal. Hover steps: those within
    ``near`` of the goal of an episode that had not arrived yet (all of them but the arriving one). The
    joint motion is the mean |dq| per step over consecutive hover steps, arm and wrist joints apart.
    ``hazard_gap`` (T,), the arm's least distance to H, gives its value at the episode's last step;
    ``std`` (T,), the policy's mean spread before the tanh, its mean over the hover steps."""
    t_end = int(ends)
    inside = goal_dist[:t_end] < near
    if arrived:
        inside[t_end - 1] = False  # the arriving step is not a hover step
    steps = int(inside.sum())
    dq = np.abs(np.diff(np.unwrap(qpos[:t_end], axis=0), axis=0))  # (t_end - 1, 6), wrap-safe
    both = inside[:-1] & inside[1:]
    arm = float(dq[both][:, ARM_JOINTS].mean()) if both.any() else float("nan")
    wrist = float(dq[both][:, WRIST_JOINTS].mean()) if both.any() else float("nan")
    return {
        "arrived": bool(arrived),
        "length": t_end,
        "hover_steps": steps,
        "arm_dq": arm,
        "wrist_dq": wrist,
        "hazard_gap_at_end": float(hazard_gap[t_end - 1]),
        "hover_std": float(std[:t_end][inside].mean()) if steps else float("nan"),
    }


def critic_at_arrival(q: np.ndarray, reward: np.ndarray, arrives: np.ndarray) -> dict:
    """The critic over one state's candidate actions: ``q`` (M,) its values, ``reward`` (M,) each one-step
    reward, ``arrives`` (M,) bool. An arriving candidate's true value is its reward (a terminal step)."""
    top = max(1, int(round(TOP_SHARE * len(q))))
    errors = (q - reward)[arrives]
    best = np.argsort(-q)[:top]
    out = {
        "arrive_share": float(arrives.mean()),
        "arrive_share_top": float(arrives[best].mean()),
        "arriving": int(arrives.sum()),
        "terminal_error_mean": float(errors.mean()) if errors.size else None,
        "terminal_error_rms": float(np.sqrt(np.mean(errors**2))) if errors.size else None,
        "gap": float(q[arrives].mean() - q[~arrives].mean()) if arrives.any() and (~arrives).any() else None,
    }
    return out


def probe(
    run: evaluate.Run, envs: int, near: float, back: int, candidates: int, steps: int, seed: int
) -> dict[str, Any]:
    """Both measurements (module docstring) on ``run``'s policy and critic."""
    cfg = run.cfg
    env = env_lib.SafeReachEnv(dataclasses.replace(cfg.env, obstacle_phase="random"))
    sac = cfg.sac
    nets = make_networks(
        env.action_size, sac.hidden_sizes, sac.log_std_min, sac.log_std_max, cost_heads=sac.num_costs
    )
    params = run.params
    goal = jnp.asarray(cfg.env.goal, jnp.float32)
    steps = min(steps, cfg.env.max_episode_steps)
    k_reset, k_sample, k_cand = jax.random.split(jax.random.PRNGKey(seed), 3)
    resets = jax.random.split(k_reset, envs)

    start = jax.vmap(env.reset)(resets)

    def deterministic(state: env_lib.State, _: jax.Array) -> tuple[env_lib.State, dict]:
        mean, log_std = nets.actor.apply(params["actor_params"], state.obs)
        nxt = jax.vmap(env.step)(state, jnp.tanh(mean))  # deterministic_action's tanh of the mean
        return nxt, {
            "dist": jnp.linalg.norm(state.obs[:, FLANGE] - goal, axis=-1),
            "qpos": state.obs[:, QPOS],
            "hazard_gap": jnp.min(state.obs[:, HAZARD_GAP], axis=-1),
            "std": jnp.mean(jnp.exp(log_std), axis=-1),
            "done": nxt.done,
            "reached": nxt.metrics["reached_goal"],
        }

    def sampled(state: env_lib.State, key: jax.Array) -> tuple[env_lib.State, dict]:
        action, _ = sample_action(nets.actor, params["actor_params"], state.obs, key)
        nxt = jax.vmap(env.step)(state, action)
        return nxt, {"state": state, "done": nxt.done, "reached": nxt.metrics["reached_goal"]}

    def rollout(body: Any, length: int) -> dict:
        return jax.lax.scan(body, start, jax.random.split(k_sample, length))[1]

    # 1. THE DETERMINISTIC HOVER
    det = jax.device_get(jax.jit(lambda: rollout(deterministic, steps))())
    episodes = []
    for i in range(envs):
        ended = np.nonzero(det["done"][:, i] > 0)[0]
        t_end = int(ended[0]) + 1 if len(ended) else steps
        arrived = bool(len(ended) and det["reached"][ended[0], i] > 0)
        per_step = [det[k][:, i] for k in ("dist", "qpos")]
        episodes.append(hover(*per_step, t_end, arrived, near, det["hazard_gap"][:, i], det["std"][:, i]))

    # 2. THE CRITIC AT THE SAMPLED POLICY'S NEAR-GOAL STATES (each env's first sampled episode, if it
    # arrives within SAMPLED_STEPS)
    walk = jax.jit(lambda: rollout(sampled, min(steps, SAMPLED_STEPS)))()
    states = walk["state"]
    done_s, reached_s = np.asarray(walk["done"]), np.asarray(walk["reached"])

    @jax.jit
    def score(state: env_lib.State, key: jax.Array) -> tuple:
        actions = jax.random.uniform(key, (candidates, env.action_size), minval=-1.0, maxval=1.0)
        nxt = jax.vmap(lambda a: env.step(state, a))(actions)
        obs = jnp.broadcast_to(state.obs, (candidates, state.obs.shape[0]))
        q = jnp.min(nets.critic.apply(params["critic_params"], obs, actions), axis=0)
        return q, nxt.reward, nxt.metrics["reached_goal"] > 0

    probes = []
    for i in range(envs):
        ended = np.nonzero(done_s[:, i] > 0)[0]
        if not len(ended) or reached_s[ended[0], i] == 0:
            continue  # this env's first sampled episode did not arrive
        for b in range(back):
            t = int(ended[0]) - b
            if t < 0:
                break
            state = jax.tree.map(lambda x, t=t, i=i: x[t, i], states)
            q, reward, arrives = jax.device_get(score(state, jax.random.fold_in(k_cand, i * steps + t)))
            probes.append({"env": i, "steps_before_arrival": b, **critic_at_arrival(q, reward, arrives)})
    return {"episodes": episodes, "probes": probes}


def summary(result: dict[str, Any]) -> dict[str, Any]:
    """The figures the docs quote, from ``probe``'s per-episode and per-state records."""
    eps, probes = result["episodes"], result["probes"]
    hovering = [e for e in eps if e["hover_steps"] > 0]
    long_ones = [e for e in eps if e["hover_steps"] >= LONG_HOVER]
    others = [e for e in eps if e["hover_steps"] < LONG_HOVER]
    arm, wrist = [e["arm_dq"] for e in hovering], [e["wrist_dq"] for e in hovering]
    arriving = [p for p in probes if p["arriving"]]
    count = sum(p["arriving"] for p in arriving)  # the errors pooled over every arriving candidate
    error_mean = sum(p["arriving"] * p["terminal_error_mean"] for p in arriving) / count if count else None
    error_rms = (
        float(np.sqrt(sum(p["arriving"] * p["terminal_error_rms"] ** 2 for p in arriving) / count))
        if count
        else None
    )
    gaps = [p["gap"] for p in probes if p["gap"] is not None]
    return {
        "deterministic": {
            "episodes": len(eps),
            "goal_rate": float(np.mean([e["arrived"] for e in eps])),
            "mean_length": float(np.mean([e["length"] for e in eps])),
            "hover_steps_median": float(np.median([e["hover_steps"] for e in eps])),
            "hover_steps_max": int(max(e["hover_steps"] for e in eps)),
            "arm_dq_per_step": _mean(arm),
            "wrist_dq_per_step": _mean(wrist),
            "hover_std": _mean([e["hover_std"] for e in hovering]),
            # where the obstacle was when the long hovers ended, beside the others' (the arm's least
            # distance to H at the episode's last step)
            "long_hovers": len(long_ones),
            "hazard_gap_at_end_long": _mean([e["hazard_gap_at_end"] for e in long_ones]),
            "hazard_gap_at_end_other": _mean([e["hazard_gap_at_end"] for e in others]),
        },
        "critic": {
            "states": len(probes),
            "arriving_candidates": count,
            "terminal_error_mean": error_mean,
            "terminal_error_rms": error_rms,
            "gap_mean": _mean(gaps),
            # over the states where some candidate arrives
            "arrive_share": _mean([p["arrive_share"] for p in arriving]),
            "arrive_share_top": _mean([p["arrive_share_top"] for p in arriving]),
        },
    }


def markdown(records: list[dict[str, Any]], command: str) -> str:
    """One row per run: the deterministic hover beside what the critic knows of arriving."""
    lines = [
        "# The deterministic hover and the critic's value of arriving",
        "",
        f"Regenerate: `{command}`",
        "",
        "Deterministic: one episode per env at random obstacle phases; hover steps: within the `near` distance "
        "of the goal before arriving; |dq|: mean per step over hover steps, arm joints (pan, lift, elbow) and "
        "wrist joints; std: the policy's spread before the tanh, over hover steps; H gap at end: the arm's least "
        "distance to H at the last step of the episodes that hovered that long, and of the others. Critic: at the sampled policy's last states before it arrives, uniform candidate "
        "actions stepped once; an arriving one's true value is its reward, so the error is the critic's "
        "value minus it; top 5%: the share of the critic's best-valued candidates that arrive, beside the "
        "share of all candidates that do.",
        "",
        "| run | goal reached | length | hover steps (median, max) | arm / wrist dq | std hovering | "
        f"hovers >= {LONG_HOVER}: H gap at end (others') | critic error on arriving (mean, RMS) | "
        "Q(arrive) - Q(other) | arriving: top 5% / all |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in records:
        d, c = r["summary"]["deterministic"], r["summary"]["critic"]
        lines.append(
            f"| {r['run']} | {d['goal_rate']:.3f} | {d['mean_length']:.0f} | {d['hover_steps_median']:.0f}, "
            f"{d['hover_steps_max']} | {_fmt(d['arm_dq_per_step'], '{:.4f}')} / {_fmt(d['wrist_dq_per_step'], '{:.4f}')} | "
            f"{_fmt(d['hover_std'], '{:.2f}')} | {d['long_hovers']}: {_fmt(d['hazard_gap_at_end_long'], '{:.3f}')} "
            f"({_fmt(d['hazard_gap_at_end_other'], '{:.3f}')}) | "
            f"{_fmt(c['terminal_error_mean'], '{:.2f}')}, {_fmt(c['terminal_error_rms'], '{:.2f}')} | "
            f"{_fmt(c['gap_mean'], '{:.2f}')} | {_fmt(c['arrive_share_top'], '{:.2f}')} / "
            f"{_fmt(c['arrive_share'], '{:.2f}')} |"
        )
    return "\n".join(lines) + "\n"


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(kept)) if kept else None


def main(argv: list[str] | None = None) -> int:
    from mjx_safe_sac.cli_options import OneLineParser  # the CLIs' one-line errors

    parser = OneLineParser(
        prog="python -m mjx_safe_sac.evaluation.goal_critic",
        description="The deterministic policy's hover near the goal, and the critic's value of arriving.",
    )
    parser.add_argument("paths", nargs="+", type=Path, help="run directories or experiment roots")
    parser.add_argument(
        "--checkpoint",
        type=evaluate.checkpoint_arg,
        default="final",
        help="final, best, latest, eval:ENV_STEPS or an iteration, as eval.py's",
    )
    parser.add_argument("--envs", type=int, default=32, help="episodes of each policy, one per env")
    parser.add_argument(
        "--near", type=float, default=0.12, help="within this of the goal (m) counts as hovering"
    )
    parser.add_argument("--back", type=int, default=3, help="states probed before each sampled arrival")
    parser.add_argument("--candidates", type=int, default=1024, help="uniform actions scored per state")
    parser.add_argument("--steps", type=int, default=3000, help="steps simulated (at most the time limit)")
    parser.add_argument("--seed", type=int, default=0, help="resets, sampled actions and candidates")
    parser.add_argument(
        "--out", type=Path, help="where goal_critic.json and summary.md go (default: print only)"
    )
    args = parser.parse_args(argv)
    for name in ("envs", "back", "candidates", "steps"):
        if getattr(args, name) < 1:
            parser.exit(2, f"{parser.prog}: error: --{name}: must be >= 1, got {getattr(args, name)}\n")
    if not args.near > 0:
        parser.exit(2, f"{parser.prog}: error: --near: must be > 0, got {args.near}\n")
    missing = [p for p in args.paths if not p.exists()]
    if missing:
        parser.exit(2, f"{parser.prog}: error: {missing[0]}: no such run directory or experiment root\n")
    runs = run_dirs(args.paths)
    if not runs:
        parser.exit(
            2,
            f"{parser.prog}: error: no run directory (config.json and episodes.csv) under {args.paths[0]}\n",
        )
    try:
        loaded = [evaluate.load_run(path, args.checkpoint) for path in runs]  # every error before any work
    except evaluate.EvalError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    options = {k: v for k, v in vars(args).items() if k not in ("paths", "out")}
    records = []
    for path, run in zip(runs, loaded):
        result = probe(run, args.envs, args.near, args.back, args.candidates, args.steps, args.seed)
        record = {"run": str(path), "checkpoint": run.checkpoint, "summary": summary(result), **result}
        print(f"{path}: {json.dumps(record['summary'])}", flush=True)
        records.append(record)
    command = "python -m mjx_safe_sac.evaluation.goal_critic " + " ".join(str(p) for p in args.paths)
    command += "".join(f" --{k} {v}" for k, v in options.items() if v != parser.get_default(k))
    if args.out is not None:
        command += f" --out {args.out}"
        args.out.mkdir(parents=True, exist_ok=True)
        report = {"command": command, "options": options, "where": measured_where(), "runs": records}
        (args.out / "goal_critic.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
        (args.out / "summary.md").write_text(markdown(records, command))
    print(markdown(records, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
