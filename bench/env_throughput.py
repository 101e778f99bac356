"""Environment throughput: the batched MJX step under jit beside the Gymnasium (MuJoCo C) env.

The MJX number is the full step (kinematics, obstacle, costs, observation, auto-reset) with random
actions, ``jax.jit`` of a ``lax.scan`` over ``jax.vmap(env.step)``: compiled once per env count, called
twice to warm up, then the median of a few timed calls. The Gymnasium number is one env stepped from
Python with random actions, resetting when an episode ends.

    python bench/env_throughput.py [--envs 1 64 1024] [--steps 1000] [--json PATH]

``--motions`` adds a row per obstacle motion (``--obstacle-motion``) at ``--motion-envs`` envs, the
default motion timed again beside them in the same run, with each one's ratio to it.

``--variants NAME ...`` does the same for every task variant of the README's "Task variants" sections
(``--variants all`` for each of them): one row per variant at ``--motion-envs`` envs, the default task
timed again beside them, alternating, with each one's ratio to it. Position control's row also gives
its cost per physics substep.

``--controls position`` does the same for the control modes (``--control``) at ``--motion-envs`` envs, the
kinematic default beside it, and reports each one's cost per physics substep as well (``--substeps``
physics steps per control step under position control; one kinematics pass counts as one for kinematic).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

import mjx_safe_sac  # noqa: F401  (sets the XLA:CPU flag before JAX starts)
from mjx_safe_sac.config import CONTROLS, OBSTACLE_MOTIONS, EnvConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.env import SafeReachEnv, State, batch_reset

# Each task variant as its changes to the default EnvConfig (beyond the paper; see README "Task variants").
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "phase_random": {"obstacle_phase": "random"},
    "random_bounce": {"obstacle_motion": "random_bounce"},
    "random_bounce_speeds": {"obstacle_motion": "random_bounce", "obstacle_speed_range": (0.004, 0.016)},
    "orbit": {"obstacle_motion": "orbit"},
    "obstacles2": {"num_obstacles": 2},
    "obstacles3": {"num_obstacles": 3},
    "cost_flip": {"cost_noise": "flip"},
    "cost_distance": {"cost_noise": "distance"},
    "position": {"control": "position"},
}


def alternating_rates(
    cfgs: dict[str, EnvConfig], num_envs: int, steps: int, repeats: int
) -> dict[str, float]:
    """Median env-steps/s of each config, the configs timed in alternating order over ``repeats`` rounds so a
    load change on a shared machine hits them alike."""
    envs = {name: SafeReachEnv(cfg) for name, cfg in cfgs.items()}
    rates: dict[str, list[float]] = {name: [] for name in envs}
    for r in range(repeats):
        for name in envs if r % 2 == 0 else list(envs)[::-1]:
            rates[name].append(mjx_steps_per_second(envs[name], num_envs, steps, 1))
    return {name: statistics.median(v) for name, v in rates.items()}


def mjx_steps_per_second(env: SafeReachEnv, num_envs: int, steps: int, repeats: int) -> float:
    """Env-steps/s of ``steps`` batched steps of ``num_envs`` envs, compiled once, after two warm-ups."""
    step = jax.vmap(env.step)

    @jax.jit
    def rollout(state: State, key: jax.Array) -> tuple[State, jax.Array, jax.Array]:
        def body(carry: tuple[State, jax.Array], _: None) -> tuple[tuple[State, jax.Array], jax.Array]:
            state, key = carry
            key, sub = jax.random.split(key)
            action = jax.random.uniform(sub, (num_envs, task.ACTION_SIZE), minval=-1.0, maxval=1.0)
            state = step(state, action)
            return (state, key), state.cost.sum()

        (state, key), costs = jax.lax.scan(body, (state, key), None, length=steps)
        return state, key, costs.sum()

    state = batch_reset(env, jax.random.PRNGKey(0), num_envs)
    key = jax.random.PRNGKey(1)
    # Two warm-up calls: the first compiles; the second catches a recompile for changed argument
    # shardings (outputs of the first call are committed, eager inputs are not).
    for _ in range(2):
        state, key, total = rollout(state, key)
        total.block_until_ready()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state, key, total = rollout(state, key)
        total.block_until_ready()
        times.append(time.perf_counter() - start)
    return num_envs * steps / statistics.median(times)


def gym_steps_per_second(steps: int) -> float:
    """Steps/s of the Gymnasium env on MuJoCo C, one env, random actions, resets included."""
    from mjx_safe_sac.envs.gym_env import SafeReachGymEnv  # the optional gym extra

    env = SafeReachGymEnv()
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (steps, task.ACTION_SIZE)).astype(np.float32)
    for action in actions[: min(100, steps)]:  # warm-up
        env.step(action)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024], help="env counts to time")
    parser.add_argument("--steps", type=int, default=1000, help="steps per timed call (per env)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per env count (median taken)")
    parser.add_argument("--gym-steps", type=int, default=5000, help="steps of the Gymnasium env to time")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    parser.add_argument(
        "--motions", nargs="*", default=[], choices=OBSTACLE_MOTIONS, help="obstacle motions to time too"
    )
    parser.add_argument(
        "--motion-envs", type=int, default=64, help="env count of the motion and control rows"
    )
    parser.add_argument(
        "--controls", nargs="*", default=[], choices=CONTROLS, help="control modes to time too"
    )
    parser.add_argument(
        "--substeps", type=int, default=EnvConfig().substeps, help="position control's substeps"
    )
    parser.add_argument(
        "--variants", nargs="*", default=[], choices=[*VARIANTS, "all"], help="task variants to time too"
    )
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or args.gym_steps < 1 or min(args.envs) < 1 or args.substeps < 1:
        parser.error("--envs, --steps, --repeats, --gym-steps and --substeps must be positive")

    env = SafeReachEnv()
    gym_rate = gym_steps_per_second(args.gym_steps)
    rows = []
    print(f"{'envs':>6}  {'MJX env-steps/s':>16}  {'gym steps/s':>12}  {'MJX / gym':>9}")
    for n in args.envs:
        rate = mjx_steps_per_second(env, n, args.steps, args.repeats)
        rows.append(
            {"num_envs": n, "mjx_steps_per_s": rate, "gym_steps_per_s": gym_rate, "ratio": rate / gym_rate}
        )
        print(f"{n:>6}  {rate:>16,.0f}  {gym_rate:>12,.0f}  {rate / gym_rate:>9.1f}", flush=True)

    motion_rows = []
    if args.motions:
        # The default motion beside each variant, alternating, so a load change hits both.
        base = EnvConfig().obstacle_motion
        cfgs = {m: EnvConfig(obstacle_motion=m) for m in {base, *args.motions}}
        rates = alternating_rates(cfgs, args.motion_envs, args.steps, args.repeats)
        base_rate = rates[base]
        print(f"\n{'motion':>8}  {'MJX env-steps/s':>16}  {'vs ' + base:>10}  ({args.motion_envs} envs)")
        for m in cfgs:
            rate = rates[m]
            motion_rows.append({"motion": m, "num_envs": args.motion_envs, "mjx_steps_per_s": rate,
                                "vs_default": rate / base_rate})  # fmt: skip
            print(f"{m:>8}  {rate:>16,.0f}  {rate / base_rate:>10.2f}", flush=True)

    control_rows = []
    if args.controls:
        # As the motions: the default beside each variant, alternating, so a load change hits both.
        base = EnvConfig().control
        cfgs = {c: EnvConfig(control=c, substeps=args.substeps) for c in {base, *args.controls}}
        rates = alternating_rates(cfgs, args.motion_envs, args.steps, args.repeats)
        base_rate = rates[base]
        print(f"\n{'control':>9}  {'MJX env-steps/s':>16}  {'vs ' + base:>12}  {'us/substep/env':>14}  "
              f"({args.motion_envs} envs)")  # fmt: skip
        for c in cfgs:
            rate = rates[c]
            substeps = cfgs[c].substeps if c == "position" else 1
            per_substep = 1e6 / (rate * substeps)  # microseconds per env per physics substep
            control_rows.append({"control": c, "num_envs": args.motion_envs, "substeps": substeps,
                                 "mjx_steps_per_s": rate, "vs_default": rate / base_rate,
                                 "us_per_substep_per_env": per_substep})  # fmt: skip
            print(f"{c:>9}  {rate:>16,.0f}  {rate / base_rate:>12.3f}  {per_substep:>14.3f}", flush=True)

    variant_rows = []
    names = list(VARIANTS) if "all" in args.variants else list(dict.fromkeys(["default", *args.variants]))
    if args.variants:
        cfgs = {name: EnvConfig(**VARIANTS[name], substeps=args.substeps) for name in names}
        rates = alternating_rates(cfgs, args.motion_envs, args.steps, args.repeats)
        print(f"\n{'variant':>21}  {'MJX env-steps/s':>16}  {'vs default':>10}  ({args.motion_envs} envs)")
        for name in names:
            rate = rates[name]
            row = {"variant": name, "num_envs": args.motion_envs, "mjx_steps_per_s": rate,
                   "vs_default": rate / rates["default"]}  # fmt: skip
            extra = ""
            if cfgs[name].control == "position":
                row["us_per_substep_per_env"] = 1e6 / (rate * cfgs[name].substeps)
                extra = f"  ({row['us_per_substep_per_env']:.3f} us per physics substep per env)"
            variant_rows.append(row)
            print(f"{name:>21}  {rate:>16,.0f}  {rate / rates['default']:>10.2f}{extra}", flush=True)

    result = {
        "steps_per_call": args.steps,
        "repeats": args.repeats,
        "gym_steps": args.gym_steps,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "machine": platform.machine(),
        "rows": rows,
        "motions": motion_rows,
        "controls": control_rows,
        "variants": variant_rows,
    }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
