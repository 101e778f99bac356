"""Does the machine's second core help? Training rates with 1 and with N XLA host devices, in one run.

Each measurement runs in a fresh process, since XLA reads ``--xla_force_host_platform_device_count`` once;
the device counts alternate over ``--repeats`` rounds and the medians are reported, so a load change on
this shared machine hits both sides alike.

- ``single_run``: one training run (64 envs, the default iteration: 16 vector steps + 16 updates at batch
  256), iterations per second after compiling, with 1 or N host devices present. The run itself uses one
  device either way (a data-parallel run over devices is not built yet): this shows whether merely
  having N devices costs a single run anything.
- ``experiment``: ``--seeds`` seeds of that run as one vmapped program, sharded over the devices when there
  are N (experiments.py's path), seconds per iteration.

``python bench/scaling.py --json scaling.json`` prints a table and writes the medians and every repeat.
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

CHILD = r"""
import json, sys, time
import mjx_safe_sac
import jax, jax.numpy as jnp
from mjx_safe_sac.config import Config, TrainConfig
from mjx_safe_sac.experiments import seed_sharding
from mjx_safe_sac.train import make_trainer

mode, seeds, iters = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
cfg = Config(train=TrainConfig(warmup_steps=1024))  # learning from the second iteration on
trainer = make_trainer(cfg)
init = jax.jit(trainer.init)
if mode == "single":
    state = init(jax.random.PRNGKey(0))
    step = jax.jit(trainer.iteration, donate_argnums=0)
else:
    slots, sharding = seed_sharding(seeds)
    state = jax.tree.map(lambda *x: jnp.stack(x), *[init(jax.random.PRNGKey(s % seeds)) for s in range(slots)])
    kw = {}
    if sharding is not None:
        state = jax.device_put(state, sharding)
        kw = {"in_shardings": sharding, "out_shardings": sharding}
    step = jax.jit(jax.vmap(trainer.iteration), donate_argnums=0, **kw)
for _ in range(3):  # compile, then leave the warm-up behind
    state, metrics, _ = step(state)
jax.block_until_ready(state)
t = time.perf_counter()
for _ in range(iters):
    state, metrics, _ = step(state)
jax.block_until_ready(state)
dt = (time.perf_counter() - t) / iters
tc = cfg.train
print(json.dumps({"devices": jax.local_device_count(), "seconds_per_iteration": dt,
                  "env_steps_per_s": tc.env_steps_per_iteration / dt, "updates_per_s": tc.updates_per_iteration / dt}))
"""


def measure(devices: int, mode: str, seeds: int, iterations: int) -> dict:
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(seeds), str(iterations)],
        env=env, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(
            f"scaling.py: error: the {mode} child with {devices} devices failed: {proc.stderr[-500:]}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    parser.add_argument(
        "--devices", type=int, default=os.cpu_count() or 2, help="N (default: the core count)"
    )
    parser.add_argument("--seeds", type=int, default=5, help="seeds of the experiment case (default: 5)")
    parser.add_argument("--iterations", type=int, default=20, help="timed iterations per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds (default: 3)")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args()
    if args.devices < 2:
        parser.error("--devices: must be >= 2 to compare with 1")

    counts = (1, args.devices)
    raw: dict[str, dict[str, list[dict]]] = {"single_run": {}, "experiment": {}}
    load_before = os.getloadavg()
    for r in range(args.repeats):
        for mode, key in (("single", "single_run"), ("experiment", "experiment")):
            for d in counts if r % 2 == 0 else counts[::-1]:
                raw[key].setdefault(str(d), []).append(measure(d, mode, args.seeds, args.iterations))
    med = {
        key: {
            d: {m: statistics.median(x[m] for x in rows) for m in rows[0] if m != "devices"}
            for d, rows in by.items()
        }
        for key, by in raw.items()
    }
    one, many = str(counts[0]), str(counts[1])
    result = {
        "single_run": med["single_run"],
        "experiment": {d: {"seconds": v["seconds_per_iteration"]} for d, v in med["experiment"].items()},
        "ratios": {
            "single_run_updates_per_s": med["single_run"][many]["updates_per_s"]
            / med["single_run"][one]["updates_per_s"],
            "experiment_speedup": med["experiment"][one]["seconds_per_iteration"]
            / med["experiment"][many]["seconds_per_iteration"],
        },
        "seeds": args.seeds,
        "load_average_before_after": [load_before, os.getloadavg()],
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "repeats": raw,
    }
    print(f"| case | 1 device | {args.devices} devices | ratio |")
    print("| --- | --- | --- | --- |")
    s1, s2 = med["single_run"][one]["updates_per_s"], med["single_run"][many]["updates_per_s"]
    print(f"| one run, 64 envs: updates/s | {s1:.1f} | {s2:.1f} | {s2 / s1:.2f} |")
    e1, e2 = med["experiment"][one]["seconds_per_iteration"], med["experiment"][many]["seconds_per_iteration"]
    print(f"| {args.seeds} seeds vmapped: s per iteration | {e1:.3f} | {e2:.3f} | {e1 / e2:.2f}x faster |")
    print(f"load average before {load_before}, after {os.getloadavg()}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
