"""Where one gradient update's time goes: a per-op profile of the compiled update on XLA:CPU.

    python bench/update_profile.py [--updates 64] [--rounds 3] [--top 20] [--json PATH]

Compiles a ``lax.scan`` of ``--updates`` updates of the default config (batch 256, (128, 128) networks,
random batches of the default observation's size), times it, then records ``--rounds`` scans under
``jax.profiler`` with XLA:CPU's per-op trace events on (``--xla_cpu_enable_xprof_traceme``, set here
before JAX starts). Each op's time is summed per update and grouped two ways: by kind (the op's name without
its number: ``ynn_fusion`` is a dot that YNNPACK runs, ``dot`` one that XLA runs itself, ``while`` a loop,
``copy`` a buffer copy, the rest elementwise fusions) and by what the op computes, read from the op's
source location in the compiled HLO (the actor's, twin critics' or cost critic's forward or backward pass,
the random draws, and the rest: optimizer steps, soft targets, lambda). On two cores XLA runs independent
ops at once, so the ops' summed time exceeds the wall-clock per update; pin to one core
(``taskset -c 0``) for a profile whose sum is the wall-clock. Prints both tables and writes them to
``--json`` with where it was measured (machine, load, code version: ``competence.measured_where``). The scan compiles as train.py compiles its
iterations (``xla_flags.iteration_compiler_options``); ``--emitters-off`` with the package's flag alone.
"""

from __future__ import annotations

import os

# Before JAX starts: per-op trace events cost nothing measurable beside an update (~3 ms).
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), "--xla_cpu_enable_xprof_traceme=true"])

import argparse  # noqa: E402
import collections  # noqa: E402
import functools  # noqa: E402
import glob  # noqa: E402
import gzip  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_safe_sac  # noqa: E402, F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.batch import Transition  # noqa: E402
from mjx_safe_sac.agents.losses import init_agent, make_update, policy_noise  # noqa: E402
from mjx_safe_sac.config import Config  # noqa: E402
from mjx_safe_sac.envs.env import SafeReachEnv  # noqa: E402
from mjx_safe_sac.evaluation.competence import measured_where  # noqa: E402
from mjx_safe_sac.xla_flags import iteration_compiler_options  # noqa: E402

NETWORKS = {"Actor": "actor", "TwinQ": "twin critics", "CostQ": "cost critic"}


def random_batches(n: int, batch: int, obs: int, act: int, seed: int = 0) -> Transition:
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Transition(
        obs=f32(rng.normal(size=(n, batch, obs))),
        action=f32(rng.uniform(-1, 1, size=(n, batch, act))),
        reward=f32(rng.normal(size=(n, batch))),
        cost=f32(rng.uniform(size=(n, batch)) < 0.1),
        next_obs=f32(rng.normal(size=(n, batch, obs))),
        terminal=f32(np.zeros((n, batch))),
    )


def role(op_name: str) -> str:
    """What an op computes, from its HLO source location (jax's op_name metadata)."""
    for net, label in NETWORKS.items():
        if f"transpose(jvp({net}))" in op_name:
            return f"{label}: backward"
    for net, label in NETWORKS.items():
        if f"jvp({net})" in op_name or f"/{net}/" in op_name:
            return f"{label}: forward"
    if any(s in op_name for s in ("_normal", "_uniform", "threefry", "_randint")):
        return "random draws"
    return "the rest: optimizer steps, soft targets, lambda, losses"


def op_roles(hlo_text: str) -> dict[str, str]:
    roles = {}
    for m in re.finditer(r"^\s+(?:ROOT )?%([\w.\-]+) = [^\n]*?op_name=\"([^\"]*)\"", hlo_text, re.M):
        roles[m.group(1)] = role(m.group(2))
    return roles


def main() -> None:
    parser = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=64, help="updates per compiled scan (default 64)")
    parser.add_argument("--rounds", type=int, default=3, help="scans recorded under the profiler (default 3)")
    parser.add_argument("--repeats", type=int, default=15, help="timed scans before profiling (default 15)")
    parser.add_argument("--top", type=int, default=20, help="op kinds printed (default 20)")
    parser.add_argument("--json", type=str, default=None, help="also write the tables here")
    parser.add_argument(
        "--emitters-off", action="store_true", help="compile with the package's XLA flag alone (no override)"
    )
    args = parser.parse_args()
    for name in ("updates", "rounds", "repeats", "top"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")

    cfg = Config()
    env = SafeReachEnv(cfg.env)
    obs, act, batch = env.observation_size, env.action_size, cfg.sac.batch_size
    update = make_update(cfg.sac, act, cfg.log_prob_offset, None, cfg.lambda_clock_scale)
    batches = random_batches(args.updates, batch, obs, act)

    # Compiled as train.py compiles its iterations (the fusion emitters back on, xla_flags), or with the
    # package's flag alone (--emitters-off).
    options = {} if args.emitters_off else iteration_compiler_options(cfg.env.control)

    @functools.partial(jax.jit, compiler_options=options)
    def scan_updates(agent, batches, key):
        # The policy noise drawn before the scan, as the trainer draws it (train.make_trainer).
        keys = jax.random.split(key, args.updates)
        noise = jax.vmap(lambda k: policy_noise(k, batch, act))(keys)

        def body(agent, xs):
            batch_, k, eps = xs
            agent, metrics = update(agent, batch_, k, noise=eps)
            return agent, metrics["critic_loss"]

        return jax.lax.scan(body, agent, (batches, keys, noise))

    agent = init_agent(cfg.sac, obs, act, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    compiled = scan_updates.lower(agent, batches, key).compile()
    roles = op_roles(compiled.as_text())
    for _ in range(2):
        jax.block_until_ready(compiled(agent, batches, key))
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(agent, batches, key))
        times.append(time.perf_counter() - t)
    ms_per_update = 1e3 * statistics.median(times) / args.updates

    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            for _ in range(args.rounds):
                jax.block_until_ready(compiled(agent, batches, key))
        (path,) = glob.glob(f"{trace_dir}/plugins/profile/*/*.trace.json.gz")
        events = json.load(gzip.open(path))["traceEvents"]
    n = args.rounds * args.updates
    by_kind: collections.Counter = collections.Counter()
    count: collections.Counter = collections.Counter()
    by_role: collections.Counter = collections.Counter()
    for e in events:
        name = e.get("args", {}).get("hlo_op")  # an op of the compiled program (not a host-side event)
        if e.get("ph") != "X" or name is None or e.get("name") != name:
            continue
        kind = re.sub(r"\.\d+$", "", name)
        by_kind[kind] += e["dur"]
        count[kind] += 1
        by_role[roles.get(name, role(""))] += e["dur"]
    op_us = sum(by_kind.values()) / n
    print(
        f"{ms_per_update:.3f} ms per update (median of {args.repeats} scans of {args.updates}); ops' summed time "
        f"{op_us / 1e3:.3f} ms per update, {sum(count.values()) / n:.0f} ops"
    )
    print(f"{'op kind':32s} {'us/update':>10s} {'ops/update':>11s}")
    kinds = []
    for kind, us in by_kind.most_common(args.top):
        kinds.append({"kind": kind, "us_per_update": us / n, "ops_per_update": count[kind] / n})
        print(f"{kind:32s} {us / n:10.1f} {count[kind] / n:11.1f}")
    print(f"\n{'what the ops compute':56s} {'us/update':>10s} {'share':>6s}")
    role_rows = []
    for what, us in by_role.most_common():
        role_rows.append({"role": what, "us_per_update": us / n, "share": us / n / op_us})
        print(f"{what:56s} {us / n:10.1f} {100 * us / n / op_us:5.1f}%")
    if args.json:
        record = {
            "ms_per_update": ms_per_update,
            "op_ms_per_update": op_us / 1e3,
            "ops_per_update": sum(count.values()) / n,
            "by_kind": kinds,
            "by_role": role_rows,
            "settings": {
                "updates": args.updates,
                "rounds": args.rounds,
                "batch": batch,
                "obs": obs,
                "compiler_options": options,
            },
            "where": measured_where(),
            "jax": jax.__version__,
        }
        with open(args.json, "w") as f:
            json.dump(record, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
