"""Learning, not only speed: wall-clock to a 95% goal rate, ours against Brax's SAC, on the same task.

    pip install -e ".[bench]"
    python bench/peers_learning.py --json learning.json [--seed 0] [--max-steps 1500000]

Both at 64 envs, batch 256, (128, 128) networks, Adam 1e-4, gamma 0.99, tau 0.005, 1 update per vector
step, 300k replay capacity, one device:

- **ours**: the default run (scalarized SAC with its cost critic and lambda, alpha fixed at 0.05, 10,240
  env steps of uniform random warm-up);
- **Brax**: its SAC (``brax.training.agents.sac``) on ``mjx_safe_sac.envs.brax_env``, unconstrained (reward
  only, the cost unseen), its temperature learned, its buffer prefilled with 10,240 env steps of its
  initial policy.

Every ``--eval-every`` env steps each side is evaluated the same way: 64 fresh envs (obstacle at its
start), the stochastic policy for 400 steps, the share of envs whose first episode ends at the goal
(Brax's own evaluator computes exactly this from our env's ``reached_goal`` metric). A side stops at the
first evaluation at or above ``--goal-rate`` (0.95). Reported: env steps and training wall-clock (compile
included, evaluation excluded: Brax's ``training/walltime``, and ours timed the same way) at that point,
and ours's training-time collisions and violation steps until then.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import functools, json, sys, time
import mjx_safe_sac  # XLA flags before JAX starts
import jax, jax.numpy as jnp

args = json.loads(sys.argv[1])
NUM_ENVS, EVAL_STEPS, WARMUP = 64, 400, 10_240
trace = []


def report(**row):
    trace.append(row)
    print("EVAL " + json.dumps(row), flush=True)


def ours():
    from mjx_safe_sac.config import Config, TrainConfig
    from mjx_safe_sac.agents.networks import make_networks, sample_action
    from mjx_safe_sac.training.train import make_trainer

    cfg = Config(train=TrainConfig(num_envs=NUM_ENVS, warmup_steps=WARMUP, seed=args["seed"]))
    trainer = make_trainer(cfg)
    env = trainer.env
    nets = make_networks(env.action_size, cfg.sac.hidden_sizes, cfg.sac.log_std_min, cfg.sac.log_std_max)

    @jax.jit
    def goal_rate(actor_params, key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, NUM_ENVS))

        def body(carry, k):
            state, active, reached = carry
            action, _ = sample_action(nets.actor, actor_params, state.obs, k)
            state = jax.vmap(env.step)(state, action)
            reached = reached + active * state.metrics["reached_goal"]
            return (state, active * (1.0 - state.done), reached), None

        ones = jnp.ones(NUM_ENVS)
        (_, _, reached), _ = jax.lax.scan(body, (state, ones, 0.0 * ones), jax.random.split(k_act, EVAL_STEPS))
        return jnp.mean(reached)

    # As train.py compiles it (xla_flags.iteration_compiler_options).
    from mjx_safe_sac.xla_flags import iteration_compiler_options

    options = iteration_compiler_options(cfg.env.control)
    iteration = jax.jit(trainer.iteration, donate_argnums=0, compiler_options=options)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(args["seed"]))
    eval_key = jax.random.PRNGKey(10_000 + args["seed"])
    train_seconds, next_eval = 0.0, args["eval_every"]
    while True:
        t = time.perf_counter()
        state, metrics, _ = iteration(state)
        jax.block_until_ready(state)
        train_seconds += time.perf_counter() - t
        steps = int(state.env_steps)
        if steps >= next_eval or steps >= args["max_steps"]:
            next_eval += args["eval_every"]
            eval_key, k = jax.random.split(eval_key)
            rate = float(goal_rate(state.agent.actor_params, k))
            report(env_steps=steps, train_seconds=train_seconds, goal_rate=rate,
                   collisions=float(state.totals["collisions"]), violation_steps=float(state.totals["violations"]),
                   episodes=float(state.totals["episodes"]))
            if rate >= args["goal_rate"] or steps >= args["max_steps"]:
                return


class Reached(Exception):
    pass


def brax():
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac
    from mjx_safe_sac.envs import brax_env

    def progress(step, metrics):
        if "eval/episode_reached_goal" not in metrics or "training/walltime" not in metrics:
            return
        rate = float(metrics["eval/episode_reached_goal"])
        report(env_steps=int(step), train_seconds=float(metrics["training/walltime"]), goal_rate=rate)
        if rate >= args["goal_rate"]:
            raise Reached

    num_evals = -(-args["max_steps"] // args["eval_every"]) + 1
    try:
        brax_sac.train(
            environment=brax_env.SafeReachBraxEnv(),
            num_timesteps=args["max_steps"],
            episode_length=EVAL_STEPS,
            wrap_env_fn=brax_env.wrap_for_training,
            num_envs=NUM_ENVS,
            num_eval_envs=NUM_ENVS,
            learning_rate=1e-4,
            discounting=0.99,
            tau=0.005,
            batch_size=256,
            num_evals=num_evals,
            min_replay_size=WARMUP,
            max_replay_size=300_000,
            grad_updates_per_step=1,
            network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(128, 128)),
            max_devices_per_host=1,
            progress_fn=progress,
            seed=args["seed"],
        )
    except Reached:
        pass


{"ours": ours, "brax": brax}[args["runner"]]()
print("DONE " + json.dumps(trace), flush=True)
"""


def run(runner: str, args: argparse.Namespace) -> list[dict]:
    spec = {
        "runner": runner,
        "seed": args.seed,
        "max_steps": args.max_steps,
        "eval_every": args.eval_every,
        "goal_rate": args.goal_rate,
    }
    t = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, json.dumps(spec)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    trace: list[dict] = []
    for line in proc.stdout:
        if line.startswith("EVAL "):
            row = json.loads(line[5:])
            trace.append(row)
            print(
                f"{runner:5s} {row['env_steps']:>10,} env steps  {row['train_seconds']:7.1f} s  "
                f"goal rate {row['goal_rate']:.3f}",
                flush=True,
            )
    proc.wait()
    if proc.returncode != 0 or not trace:
        raise SystemExit(f"{runner} failed (exit {proc.returncode}): {proc.stderr.read()[-800:]}")
    print(f"{runner}: process {time.perf_counter() - t:.0f} s", flush=True)
    return trace


def main() -> None:
    parser = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=1_500_000, help="env steps at most, per side")
    parser.add_argument("--eval-every", type=int, default=65_536, help="env steps between evaluations")
    parser.add_argument("--goal-rate", type=float, default=0.95)
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    if not 0 < args.goal_rate <= 1:
        parser.error("--goal-rate must be in (0, 1]")
    if args.eval_every < 64 or args.max_steps < args.eval_every:
        parser.error("--eval-every must be >= 64 and <= --max-steps")

    load_before = os.getloadavg()
    out: dict = {"settings": vars(args), "load_before": load_before}
    for runner in ("ours", "brax"):
        trace = run(runner, args)
        hit = next((row for row in trace if row["goal_rate"] >= args.goal_rate), None)
        out[runner] = {"trace": trace, "reached": hit}
        if hit:
            print(
                f"{runner}: {args.goal_rate:.0%} at {hit['env_steps']:,} env steps, {hit['train_seconds']:.1f} s"
            )
        else:
            print(f"{runner}: not reached in {args.max_steps:,} env steps")
    if out["ours"]["reached"] and out["brax"]["reached"]:
        out["ratio_wall_clock_brax_over_ours"] = (
            out["brax"]["reached"]["train_seconds"] / out["ours"]["reached"]["train_seconds"]
        )
        print(
            f"Brax / ours wall-clock to {args.goal_rate:.0%}: {out['ratio_wall_clock_brax_over_ours']:.2f}x"
        )
    out["load_after"] = os.getloadavg()
    print(f"load average before {load_before[0]:.2f}, after {out['load_after'][0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
