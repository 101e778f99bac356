"""Our trainer beside the field's references, on the same task, in one run.

    pip install -e ".[bench]"
    python bench/peers.py --json peers.json [--repeats 3]

Cases (each measurement in a fresh process; the cases alternate over ``--repeats`` rounds and the
medians are reported, so a load change on this shared machine hits every side alike):

- ``ours`` / ``brax``, 64 envs, batch 256, (128, 128) networks, 1 gradient update per vector step, 300k
  replay capacity, on one device each:
  - ``empty``: the buffer filling (under 20% full while timed);
  - ``full``: the buffer filled for real first (ours by 300k env steps of warm-up, Brax by its
    ``min_replay_size`` prefill), then timed full;
  - ``update_bound``: 64 updates per vector step, buffer filling.
  Brax's SAC runs on ``mjx_safe_sac.envs.brax_env.SafeReachBraxEnv`` (the same MJX env code), timed by its own
  per-epoch ``training/sps`` after a first, compiling epoch. Ours also trains a cost critic and lambda;
  Brax trains its temperature alpha instead (ours keeps alpha fixed).
- ``paper``: the paper's settings, 1 env and 1 update per env step: ours (``num_envs=1``) against
  Stable-Baselines3's SAC on ``SafeReachGymEnv`` (MuJoCo's C bindings; SB3 ignores the cost), both
  (128, 128), batch 256, fixed alpha 0.05, after learning has started. SB3 runs once with torch's
  default thread count and once with one thread (on the 2-core machine one thread was faster, loaded and idle);
  the headline ratio is against the faster of the two.

Env steps/s and updates/s per case; ratios ours / peer, printed and in the JSON:
``{"ours": {...}, "brax": {...}, "sb3": {...}, "ratios": {...}, "repeats": {...}}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import time_to_safe  # noqa: E402  (its git_version; neither imports the package, so XLA_FLAGS stay the user's)

ROOT = Path(__file__).resolve().parents[1]
NUM_ENVS, BATCH, HIDDEN, CAPACITY = 64, 256, (128, 128), 300_000
LEARNING_RATE, GAMMA, TAU, ALPHA = 1e-4, 0.99, 0.005, 0.05

CHILD = r"""
import json, sys, time
import mjx_safe_sac  # XLA flags before JAX starts
import jax

case = json.loads(sys.argv[1])
NUM_ENVS, BATCH, HIDDEN, CAPACITY = case["num_envs"], case["batch"], tuple(case["hidden"]), case["capacity"]
LR, GAMMA, TAU, ALPHA = case["lr"], case["gamma"], case["tau"], case["alpha"]


def ours(num_envs, updates_per_step, fill, timed_iterations):
    from mjx_safe_sac.config import Config, SACConfig, TrainConfig
    from mjx_safe_sac.training.train import make_trainer

    warmup = CAPACITY if fill == "full" else 1024  # a full buffer: 300k env steps of warm-up first
    train = TrainConfig(num_envs=num_envs, updates_per_step=updates_per_step, buffer_size=CAPACITY,
                        warmup_steps=warmup)
    sac = SACConfig(batch_size=BATCH, hidden_sizes=HIDDEN, learning_rate=LR, gamma=GAMMA, tau=TAU, alpha=ALPHA)
    cfg = Config(train=train, sac=sac)
    trainer = make_trainer(cfg)
    # As train.py compiles it (xla_flags.iteration_compiler_options).
    from mjx_safe_sac.xla_flags import iteration_compiler_options

    options = iteration_compiler_options(cfg.env.control)
    iteration = jax.jit(trainer.iteration, donate_argnums=0, compiler_options=options)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    while True:  # until learning has started (and, for "full", the buffer is full), then one more
        state, metrics, _ = iteration(state)
        if bool(metrics["learning"]) and (fill != "full" or int(state.buffer.size) == CAPACITY):
            break
    state, metrics, _ = iteration(state)
    jax.block_until_ready(state)
    t = time.perf_counter()
    for _ in range(timed_iterations):
        state, metrics, _ = iteration(state)
    jax.block_until_ready(state)
    dt = time.perf_counter() - t
    steps = timed_iterations * train.env_steps_per_iteration
    updates = timed_iterations * train.updates_per_iteration
    return {"env_steps_per_s": steps / dt, "updates_per_s": updates / dt,
            "buffer_size_after": int(state.buffer.size), "seconds": dt}


def brax(num_envs, grad_updates_per_step, fill, timed_epochs, actor_steps_per_epoch):
    import functools
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac
    from mjx_safe_sac.envs import brax_env

    prefill = CAPACITY if fill == "full" else 1024
    epochs = timed_epochs + 1  # the first epoch compiles
    num_timesteps = prefill + epochs * num_envs * actor_steps_per_epoch
    rates = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            rates.append(float(metrics["training/sps"]))

    brax_sac.train(
        environment=brax_env.SafeReachBraxEnv(),
        num_timesteps=num_timesteps,
        episode_length=1,  # the evaluator's unroll between epochs: kept negligible
        wrap_env_fn=brax_env.wrap_for_training,
        num_envs=num_envs,
        num_eval_envs=1,
        learning_rate=LR,
        discounting=GAMMA,
        tau=TAU,
        batch_size=BATCH,
        num_evals=epochs + 1,
        min_replay_size=prefill,
        max_replay_size=CAPACITY,
        grad_updates_per_step=grad_updates_per_step,
        network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=HIDDEN),
        max_devices_per_host=1,
        progress_fn=progress,
        seed=0,
    )
    timed = rates[1:]
    assert len(timed) == timed_epochs, rates
    sps = sorted(timed)[len(timed) // 2]
    return {"env_steps_per_s": sps, "updates_per_s": sps / num_envs * grad_updates_per_step,
            "epoch_rates": timed}


def sb3(timed_steps, threads=None):
    import torch
    from stable_baselines3 import SAC
    from mjx_safe_sac.envs.gym_env import SafeReachGymEnv

    if threads is not None:
        torch.set_num_threads(threads)
    model = SAC("MlpPolicy", SafeReachGymEnv(), learning_rate=LR, buffer_size=CAPACITY, learning_starts=1024,
                batch_size=BATCH, tau=TAU, gamma=GAMMA, train_freq=1, gradient_steps=1, ent_coef=ALPHA,
                policy_kwargs={"net_arch": list(HIDDEN)}, device="cpu", seed=0, verbose=0)
    model.learn(1024 + 256)  # past learning_starts, warm
    t = time.perf_counter()
    model.learn(timed_steps, reset_num_timesteps=False)
    dt = time.perf_counter() - t
    return {"env_steps_per_s": timed_steps / dt, "updates_per_s": timed_steps / dt,
            "torch_threads": torch.get_num_threads(), "seconds": dt}


fn = {"ours": ours, "brax": brax, "sb3": sb3}[case["runner"]]
print("RESULT " + json.dumps(fn(**case["args"])), flush=True)
"""

# name -> (runner, keyword arguments)
CASES: dict[str, tuple[str, dict]] = {
    "ours/empty": ("ours", {"num_envs": NUM_ENVS, "updates_per_step": 1.0, "fill": "empty", "timed_iterations": 12}),
    "brax/empty": ("brax", {"num_envs": NUM_ENVS, "grad_updates_per_step": 1, "fill": "empty", "timed_epochs": 3,
                            "actor_steps_per_epoch": 200}),
    "ours/full": ("ours", {"num_envs": NUM_ENVS, "updates_per_step": 1.0, "fill": "full", "timed_iterations": 12}),
    "brax/full": ("brax", {"num_envs": NUM_ENVS, "grad_updates_per_step": 1, "fill": "full", "timed_epochs": 3,
                           "actor_steps_per_epoch": 50}),
    "ours/update_bound": ("ours", {"num_envs": NUM_ENVS, "updates_per_step": 64.0, "fill": "empty",
                                   "timed_iterations": 2}),
    "brax/update_bound": ("brax", {"num_envs": NUM_ENVS, "grad_updates_per_step": 64, "fill": "empty",
                                   "timed_epochs": 3, "actor_steps_per_epoch": 16}),
    "ours/paper": ("ours", {"num_envs": 1, "updates_per_step": 1.0, "fill": "empty", "timed_iterations": 2}),
    "sb3/paper": ("sb3", {"timed_steps": 2048}),
    "sb3/paper_1thread": ("sb3", {"timed_steps": 2048, "threads": 1}),
}  # fmt: skip

RATIOS = {
    "vs_brax_empty_buffer": ("ours/empty", "brax/empty", "env_steps_per_s"),
    "vs_brax_full_buffer": ("ours/full", "brax/full", "env_steps_per_s"),
    "vs_brax_update_bound": ("ours/update_bound", "brax/update_bound", "updates_per_s"),
    "vs_sb3_paper_settings": ("ours/paper", "sb3/paper", "env_steps_per_s"),
    "vs_sb3_paper_settings_1thread": ("ours/paper", "sb3/paper_1thread", "env_steps_per_s"),
}


def run_case(name: str, timeout: float, capacity: int) -> dict:
    runner, args = CASES[name]
    spec = {
        "runner": runner,
        "args": args,
        "num_envs": NUM_ENVS,
        "batch": BATCH,
        "hidden": list(HIDDEN),
        "capacity": capacity,
        "lr": LEARNING_RATE,
        "gamma": GAMMA,
        "tau": TAU,
        "alpha": ALPHA,
    }
    t = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(spec)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise SystemExit(f"case {name} failed (exit {proc.returncode}): " + " | ".join(tail))
    result = json.loads(lines[-1][len("RESULT ") :])
    result["process_seconds"] = time.perf_counter() - t
    return result


def main() -> None:
    parser = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds (default 3)")
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES), metavar="CASE")
    parser.add_argument("--json", type=str, default=None, help="also write the numbers here")
    parser.add_argument("--capacity", type=int, default=CAPACITY, help="replay capacity (default 300,000)")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per case process")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    runners = {CASES[name][0] for name in args.cases}
    for module in [m for runner, m in (("brax", "brax"), ("sb3", "stable_baselines3")) if runner in runners]:
        try:
            __import__(module)
        except ImportError:
            parser.error(f"{module} is not installed: pip install -e '.[bench]'")

    load_before = os.getloadavg()
    repeats: dict[str, list[dict]] = {name: [] for name in args.cases}
    for r in range(args.repeats):
        for name in args.cases:
            result = run_case(name, args.timeout, args.capacity)
            repeats[name].append(result)
            print(
                f"round {r + 1}/{args.repeats} {name:18s} {result['env_steps_per_s']:10,.0f} env-steps/s "
                f"{result['updates_per_s']:9,.1f} updates/s  ({result['process_seconds']:.0f} s, "
                f"load {os.getloadavg()[0]:.2f})",
                flush=True,
            )

    out: dict = {"ours": {}, "brax": {}, "sb3": {}, "ratios": {}}
    for name, results in repeats.items():
        peer, case = name.split("/")
        out[peer][case] = {
            key: statistics.median(r[key] for r in results) for key in ("env_steps_per_s", "updates_per_s")
        }
    print(f"\nmedians of {args.repeats} rounds:")
    print(f"{'case':20s} {'env-steps/s':>12s} {'updates/s':>10s}")
    for peer in ("ours", "brax", "sb3"):
        for case, m in out[peer].items():
            print(f"{peer + '/' + case:20s} {m['env_steps_per_s']:12,.0f} {m['updates_per_s']:10,.1f}")
    print()
    for ratio, (mine, theirs, key) in RATIOS.items():
        if mine in repeats and theirs in repeats:
            a, b = (out[n.split("/")[0]][n.split("/")[1]][key] for n in (mine, theirs))
            out["ratios"][ratio] = a / b
            print(f"{ratio:24s} {a / b:6.2f}x  ({key})")
    if "vs_sb3_paper_settings" in out["ratios"] and "vs_sb3_paper_settings_1thread" in out["ratios"]:
        best = min(out["ratios"]["vs_sb3_paper_settings"], out["ratios"]["vs_sb3_paper_settings_1thread"])
        out["ratios"]["vs_sb3_best_threads"] = best
        print(f"{'vs_sb3_best_threads':24s} {best:6.2f}x  (against SB3's faster thread setting)")
    out["repeats"] = repeats
    out["capacity"] = args.capacity
    out["machine"] = {"cpus": os.cpu_count(), "load_before": load_before, "load_after": os.getloadavg()}
    out["code"] = time_to_safe.git_version(Path(__file__).parent)
    # A user's flags, if any: this process never imports the package, so it never adds its own here.
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    print(f"load average before {load_before[0]:.2f}, after {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
