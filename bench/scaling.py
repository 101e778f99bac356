"""Does the machine's second core help? Training rates with 1 and with N XLA host devices, in one run.

Each measurement runs in a fresh process, since XLA reads ``--xla_force_host_platform_device_count`` once;
the device counts alternate over ``--repeats`` rounds and the medians are reported, so a load change on
this shared machine hits both sides alike.

- ``devices``: one training run (64 envs, the default iteration: 16 vector steps + 16 updates at batch
  256) on 1 device, and split over all N devices (``--devices N``: 64 / N envs, a replay shard and a
  256 / N batch share per device, gradients averaged), env steps and updates per second after compiling.
- ``half_batch``: the same run on 1 device with batch 256 / N: what one device of the split run computes
  per update, so the split run's gap to it is the cost of splitting (collectives, synchronisation).
- ``split_one_thread``: the split run with ``--xla_cpu_multi_thread_eigen=false``, so each device's ops
  run on one thread and two devices do not share cores.
- ``experiment``: ``--seeds`` seeds of that run as one vmapped program, sharded over the devices when there
  are N (experiments.py's path), seconds per iteration.
- ``one_of_n``: the 1-device run in a process that has N host devices (does merely having them cost the
  one-device run anything?).
- ``processes``: the split run over N processes of one host device each (``jax.distributed``, gloo
  collectives over TCP on 127.0.0.1), the multi-host path run on one machine.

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
from mjx_safe_sac.config import Config, SACConfig, TrainConfig
from mjx_safe_sac.training.experiment_runner import seed_sharding
from mjx_safe_sac.training.train import make_trainer
from mjx_safe_sac.xla_flags import iteration_compiler_options

mode, seeds, iters = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
if mode == "processes":  # argv[4:]: coordinator, process count, this process's id
    from mjx_safe_sac.training import distributed
    distributed.initialize(sys.argv[4], int(sys.argv[5]), int(sys.argv[6]))
n = jax.device_count()
split = mode.startswith("split") or mode == "processes"
train = TrainConfig(warmup_steps=1024, devices=n if split else 1)  # learning from iteration 2 on
sac = SACConfig(batch_size=256 // n if mode == "half_batch" else 256)
cfg = Config(train=train, sac=sac)
trainer = make_trainer(cfg)
# The iteration compiled as train.py and experiments.py compile it (the dots in XLA, the emitters).
options = iteration_compiler_options(cfg.env.control)
init = jax.jit(trainer.init, out_shardings=trainer.state_sharding)
if mode != "experiment":
    state = init(jax.random.PRNGKey(0))
    step = jax.jit(trainer.iteration, donate_argnums=0, compiler_options=options)
else:
    slots, sharding = seed_sharding(seeds)
    state = jax.tree.map(lambda *x: jnp.stack(x), *[init(jax.random.PRNGKey(s % seeds)) for s in range(slots)])
    kw = {}
    if sharding is not None:
        state = jax.device_put(state, sharding)
        kw = {"in_shardings": sharding, "out_shardings": sharding}
    step = jax.jit(jax.vmap(trainer.iteration), donate_argnums=0, compiler_options=options, **kw)
for _ in range(3):  # compile, then leave the warm-up behind
    state, metrics, _ = step(state)
jax.block_until_ready(state)
t = time.perf_counter()
for _ in range(iters):
    state, metrics, _ = step(state)
jax.block_until_ready(state)
dt = (time.perf_counter() - t) / iters
train_cfg = cfg.train
print(json.dumps({"devices": jax.device_count(), "seconds_per_iteration": dt,
                  "env_steps_per_s": train_cfg.env_steps_per_iteration / dt, "updates_per_s": train_cfg.updates_per_iteration / dt}))
"""


def measure(devices: int, mode: str, seeds: int, iterations: int) -> dict:
    flags = f"--xla_force_host_platform_device_count={devices}"
    if mode == "split_one_thread":  # each device's ops on one thread, so two devices do not share cores
        flags += " --xla_cpu_multi_thread_eigen=false"
    env = {**os.environ, "XLA_FLAGS": flags}
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(seeds), str(iterations)],
        env=env, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(
            f"scaling.py: error: the {mode} child with {devices} devices failed: {proc.stderr[-500:]}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure_processes(processes: int, iterations: int) -> dict:
    """The split run over ``processes`` processes of one device each; process 0's figures."""
    import socket

    with socket.socket() as probe:  # a free port for the coordinator
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    args = ["processes", "1", str(iterations), f"127.0.0.1:{port}", str(processes)]
    children = [
        subprocess.Popen(
            [sys.executable, "-c", CHILD, *args, str(i)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i in range(processes)
    ]
    outputs = [c.communicate(timeout=1200) for c in children]
    for i, (c, (_, err)) in enumerate(zip(children, outputs)):
        if c.returncode != 0:
            raise SystemExit(f"scaling.py: error: process {i} of {processes} failed: {err[-500:]}")
    return json.loads(outputs[0][0].strip().splitlines()[-1])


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
    # (case, device count, child mode): each case's two sides alternate within a round.
    cases = {
        "devices": [(1, "single"), (args.devices, "split")],
        "half_batch": [(args.devices, "half_batch")],
        "split_one_thread": [(args.devices, "split_one_thread")],
        "experiment": [(1, "experiment"), (args.devices, "experiment")],
        "processes": [(args.devices, "processes")],
        "one_of_n": [(args.devices, "single")],
    }
    raw: dict[str, dict[str, list[dict]]] = {key: {} for key in cases}
    load_before = os.getloadavg()
    for r in range(args.repeats):
        for key, sides in cases.items():
            for d, mode in sides if r % 2 == 0 else sides[::-1]:
                if mode == "processes":
                    row = measure_processes(d, args.iterations)
                else:
                    row = measure(d, mode, args.seeds, args.iterations)
                raw[key].setdefault(str(d), []).append(row)
    med = {
        key: {
            d: {m: statistics.median(x[m] for x in rows) for m in rows[0] if m != "devices"}
            for d, rows in by.items()
        }
        for key, by in raw.items()
    }
    one, many = str(counts[0]), str(counts[1])
    dev, half, exp = med["devices"], med["half_batch"][many], med["experiment"]
    one_thread = med["split_one_thread"][many]
    procs = med["processes"][many]
    one_of_n = med["one_of_n"][many]
    result = {
        "devices": {d: {k: v[k] for k in ("env_steps_per_s", "updates_per_s")} for d, v in dev.items()},
        "processes": {many: {k: procs[k] for k in ("env_steps_per_s", "updates_per_s")}},
        "one_device_of_n": {k: one_of_n[k] for k in ("env_steps_per_s", "updates_per_s")},
        "half_batch_one_device": {k: half[k] for k in ("env_steps_per_s", "updates_per_s")},
        "split_one_thread_per_device": {k: one_thread[k] for k in ("env_steps_per_s", "updates_per_s")},
        "experiment": {d: {"seconds": v["seconds_per_iteration"]} for d, v in exp.items()},
        "ratios": {
            "split_run_updates_per_s": dev[many]["updates_per_s"] / dev[one]["updates_per_s"],
            "split_run_vs_half_batch": dev[many]["updates_per_s"] / half["updates_per_s"],
            "experiment_speedup": exp[one]["seconds_per_iteration"] / exp[many]["seconds_per_iteration"],
            "processes_updates_per_s": procs["updates_per_s"] / dev[one]["updates_per_s"],
            "one_device_of_n_updates_per_s": one_of_n["updates_per_s"] / dev[one]["updates_per_s"],
        },
        "seeds": args.seeds,
        "load_average_before_after": [load_before, os.getloadavg()],
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "repeats": raw,
    }
    n = args.devices
    print(f"| case | 1 device | {n} devices | ratio |")
    print("| --- | --- | --- | --- |")
    s1, s2 = dev[one]["updates_per_s"], dev[many]["updates_per_s"]
    print(f"| one run, 64 envs, batch 256: updates/s | {s1:.1f} | {s2:.1f} (split) | {s2 / s1:.2f} |")
    h = half["updates_per_s"]
    print(
        f"| one device at batch {256 // n} (a split device's share): updates/s | {h:.1f} | | split / it: {s2 / h:.2f} |"
    )
    t = one_thread["updates_per_s"]
    print(
        f"| split, one thread per device (--xla_cpu_multi_thread_eigen=false): updates/s | | {t:.1f} | {t / s1:.2f} |"
    )
    o = one_of_n["updates_per_s"]
    print(f"| one run on 1 of {n} host devices: updates/s | | {o:.1f} | {o / s1:.2f} |")
    p = procs["updates_per_s"]
    print(f"| split over {n} processes (jax.distributed, gloo): updates/s | | {p:.1f} | {p / s1:.2f} |")
    e1, e2 = exp[one]["seconds_per_iteration"], exp[many]["seconds_per_iteration"]
    print(f"| {args.seeds} seeds vmapped: s per iteration | {e1:.3f} | {e2:.3f} | {e1 / e2:.2f}x faster |")
    print(f"load average before {load_before}, after {os.getloadavg()}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
