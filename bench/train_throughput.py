"""Throughput of the compiled training iteration, the FLOPs of one update, and the ring buffer's insert cost.

    python bench/train_throughput.py [--num-envs 64] [--iterations 20] [--protocol paper --method lagrangian]
        [--json PATH]

Prints, for the config at the given env count (the defaults, or a protocol's values for a method):
env-steps/s and gradient updates/s of the whole iteration (collect + insert + updates), the same with
updates off (collect only) and with collection amortized away (updates only), each compiled as train.py
compiles it, and the full and updates-only ones again with the dots in YNNPACK (XLA:CPU's default, as
before 0.16) and with the package's XLA flag alone (the fusion emitters off too, as before 0.13) for the
ratios in one run; the FLOPs of one update
(XLA's own cost analysis of the compiled update, beside an analytic count of the dense layers) and the
GFLOP/s that implies, next to two measured float32 matmul rates of this machine: a 1024x1024 matmul, and a
chain of the update's own shape (batch x width @ width x width, the first hidden width; also in YNNPACK);
and the time of
one buffer insert at 10% and 100% full. Pin it to one core (``taskset -c 0``, and
``XLA_FLAGS=--xla_force_host_platform_device_count=1``) for one core's figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac import protocols
from mjx_safe_sac.agents.losses import init_agent, make_update
from mjx_safe_sac.config import METHODS, Config, ConfigError
from mjx_safe_sac.evaluation.competence import measured_where
from mjx_safe_sac.training import replay
from mjx_safe_sac.training.train import make_trainer
from mjx_safe_sac.xla_flags import DOTS_IN_XLA, iteration_compiler_options

OBS, ACT = 48, 6
FULL, UPDATES = "full iteration", "updates-dominated (1 update per env step)"


def timed(fn, *args, repeats: int = 5) -> float:
    """Median seconds of ``fn(*args)`` after two warm-up calls (compile, then a re-dispatch)."""
    for _ in range(2):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def iteration_rate(cfg: Config, iterations: int, options: dict) -> tuple[float, float]:
    """(env-steps/s, updates/s) of the iteration jitted with ``options``, with the buffer already past
    learning_starts."""
    trainer = make_trainer(cfg)
    iteration = jax.jit(trainer.iteration, donate_argnums=0, compiler_options=options)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    train_cfg = cfg.train
    warm = -(-max(train_cfg.warmup_steps, cfg.sac.batch_size) // train_cfg.env_steps_per_iteration) + 2
    for _ in range(warm):
        state, metrics, _ = iteration(state)
    jax.block_until_ready(state)
    assert train_cfg.updates_per_iteration == 0 or bool(metrics["learning"])
    t = time.perf_counter()
    for _ in range(iterations):
        state, metrics, _ = iteration(state)
    jax.block_until_ready(state)
    dt = time.perf_counter() - t
    return (
        iterations * train_cfg.env_steps_per_iteration / dt,
        iterations * train_cfg.updates_per_iteration / dt,
    )


def dense_flops(cfg: Config) -> float:
    """Analytic count: 2*in*out per sample per dense layer forward, x3 for forward + backward (weights and
    inputs), over the networks each loss runs, at the batch size."""
    sizes = cfg.sac.hidden_sizes

    def mlp(n_in: int, n_out: int) -> int:
        dims = [n_in, *sizes, n_out]
        return sum(2 * a * b for a, b in zip(dims[:-1], dims[1:], strict=True))

    actor, q = mlp(OBS, 2 * ACT), mlp(OBS + ACT, 1)
    fwd_only, fwd_bwd = 1, 3
    per_sample = (
        # critic loss: actor(s') and 2 target Qs forward; 2 online Qs forward+backward
        actor * fwd_only + 2 * q * fwd_only + 2 * q * fwd_bwd
        # cost critic loss: actor(s') and target Qc forward; Qc forward+backward
        + actor * fwd_only + q * fwd_only + q * fwd_bwd
        # actor loss: actor, 2 Qs and Qc forward+backward (gradients flow through the critics to the action)
        + actor * fwd_bwd + 3 * q * fwd_bwd
    )  # fmt: skip
    return float(per_sample * cfg.sac.batch_size)


def update_flops(cfg: Config) -> float:
    agent = init_agent(cfg.sac, OBS, ACT, jax.random.PRNGKey(0))
    batch = replay.sample(replay.init_buffer(1024, OBS, ACT), jax.random.PRNGKey(1), cfg.sac.batch_size)
    update = make_update(cfg.sac, ACT, cfg.log_prob_offset, None, cfg.lambda_clock_scale)
    compiled = jax.jit(update).lower(agent, batch, jax.random.PRNGKey(2)).compile()
    analysis = compiled.cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list) else analysis
    return float(analysis.get("flops", float("nan")))


def matmul_gflops(n: int = 1024, options: dict | None = None) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x, compiler_options=options)
    return 2 * n**3 / timed(f, a, repeats=10) / 1e9


def chain_gflops(batch: int, width: int, length: int = 2000, options: dict | None = None) -> float:
    """A scan of ``length`` (batch, width) @ (width, width) matmuls, each through a tanh: the shape of one
    hidden layer of the update, so its rate is what the update's matmuls could reach here."""
    w = jax.random.normal(jax.random.PRNGKey(0), (width, width), jnp.float32) * 0.05
    x = jax.random.normal(jax.random.PRNGKey(1), (batch, width), jnp.float32)
    f = jax.jit(
        lambda h: jax.lax.scan(lambda h, _: (jnp.tanh(h @ w), None), h, None, length=length)[0],
        compiler_options=options,
    )
    return length * 2 * batch * width * width / timed(f, x) / 1e9


def insert_times(capacity: int, insert_size: int) -> dict[str, float]:
    """Seconds per insert of ``insert_size`` transitions into a buffer 10% full and 100% full."""
    insert = jax.jit(replay.insert, donate_argnums=0)
    rng = np.random.default_rng(0)
    batch = replay.Transition(
        obs=jnp.asarray(rng.normal(size=(insert_size, OBS)), jnp.float32),
        action=jnp.asarray(rng.normal(size=(insert_size, ACT)), jnp.float32),
        reward=jnp.zeros(insert_size),
        cost=jnp.zeros(insert_size),
        next_obs=jnp.asarray(rng.normal(size=(insert_size, OBS)), jnp.float32),
        terminal=jnp.zeros(insert_size),
    )
    out = {}
    for label, fill in (("10%", 0.1), ("100%", 1.0)):
        buf = replay.init_buffer(capacity, OBS, ACT)
        buf = buf.replace(
            size=jnp.int32(int(capacity * fill)), cursor=jnp.int32(int(capacity * fill) % capacity)
        )
        for _ in range(3):  # warm-up (compile) with the donated buffer threaded through
            buf = insert(buf, batch)
        jax.block_until_ready(buf)
        times = []
        for _ in range(30):
            t = time.perf_counter()
            buf = insert(buf, batch)
            jax.block_until_ready(buf)
            times.append(time.perf_counter() - t)
        out[label] = statistics.median(times)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--iterations", type=int, default=20, help="timed iterations per configuration")
    parser.add_argument("--protocol", choices=protocols.PROTOCOLS, default="default")
    parser.add_argument(
        "--method", choices=METHODS, default="scalarized", help="the protocol's values for it"
    )
    parser.add_argument("--json", type=str, default=None, help="also write the numbers here")
    args = parser.parse_args()
    if args.num_envs < 1 or args.iterations < 1:
        parser.error("--num-envs and --iterations must be at least 1")

    try:
        base = Config()
        base = dataclasses.replace(base, sac=dataclasses.replace(base.sac, method=args.method))
        base = protocols.apply(base, args.protocol)
        base = dataclasses.replace(
            base, train=dataclasses.replace(base.train, num_envs=args.num_envs, warmup_steps=0)
        )
    except ConfigError as exc:
        parser.error(str(exc))
    train_cfg = base.train
    variants = {
        FULL: base,
        "collect only (no updates)": dataclasses.replace(
            base, train=dataclasses.replace(train_cfg, updates_per_step=0.0)
        ),
        UPDATES: dataclasses.replace(
            base,
            train=dataclasses.replace(
                train_cfg, steps_per_iteration=1, updates_per_step=float(args.num_envs)
            ),
        ),
    }
    results: dict = {
        "num_envs": args.num_envs,
        "protocol": args.protocol,
        "method": args.method,
        "config": {
            "steps_per_iteration": train_cfg.vector_steps_per_iteration,
            "updates_per_step": train_cfg.updates_per_vector_step,
            "buffer_size": train_cfg.buffer_size,
        },
    }
    print(
        f"{args.num_envs} envs, protocol {args.protocol} ({args.method}), batch {base.sac.batch_size}, "
        f"hidden {base.sac.hidden_sizes}, buffer {train_cfg.buffer_size:,}"
    )
    print(f"{'configuration':44s} {'env-steps/s':>12s} {'updates/s':>10s}")
    # As train.py compiles its iterations; then the same programs with the dots in YNNPACK (XLA:CPU's
    # default, as before 0.16), and with the package's flag alone (the emitters off too, as before 0.13).
    options = iteration_compiler_options(base.env.control)
    ynn = {k: v for k, v in options.items() if k not in DOTS_IN_XLA}
    runs = [(name, cfg, options) for name, cfg in variants.items()]
    others = {"dots in YNNPACK": ynn, "emitters off": {}}
    for label, other in others.items():
        if other != options:
            runs += [(f"{name}, {label}", variants[name], other) for name in (FULL, UPDATES)]
    for name, cfg, opts in runs:
        steps, updates = iteration_rate(cfg, args.iterations, opts)
        results[name] = {"env_steps_per_s": steps, "updates_per_s": updates}
        print(f"{name:44s} {steps:12,.0f} {updates:10,.1f}")
    for label in others:
        for name in (FULL, UPDATES):
            if f"{name}, {label}" in results:
                ratio = results[name]["env_steps_per_s"] / results[f"{name}, {label}"]["env_steps_per_s"]
                results[f"{name}: as train.py / {label}"] = ratio
                print(f"{name}: {ratio:.2f}x as train.py compiles it, against {label}")

    xla = update_flops(base)
    analytic = dense_flops(base)
    peak = matmul_gflops(options=options)
    chain = chain_gflops(base.sac.batch_size, base.sac.hidden_sizes[0], options=options)
    chain_ynn = chain_gflops(base.sac.batch_size, base.sac.hidden_sizes[0], options=ynn)
    updates_per_s = results[UPDATES]["updates_per_s"]
    results.update(
        update_flops_xla=xla,
        update_flops_analytic=analytic,
        matmul_gflops=peak,
        chain_gflops=chain,
        chain_gflops_ynnpack=chain_ynn,
        update_gflops=xla * updates_per_s / 1e9,
    )
    print(
        f"\nFLOPs of one update: {xla / 1e6:.1f} M (XLA cost analysis), {analytic / 1e6:.1f} M (dense layers, analytic)"
    )
    print(
        f"updates-only rate {updates_per_s:.1f}/s -> {xla * updates_per_s / 1e9:.1f} GFLOP/s; 1024x1024 f32 matmul here: {peak:.1f} GFLOP/s"
    )
    width = base.sac.hidden_sizes[0]
    print(
        f"a {base.sac.batch_size}x{width} @ {width}x{width} chain here: {chain:.1f} GFLOP/s (in YNNPACK: "
        f"{chain_ynn:.1f}); the update reaches {xla * updates_per_s / 1e9 / chain:.0%} of it"
    )
    print(
        f"ceiling at the 1024x1024 rate: {peak * 1e9 / xla:.0f} updates/s; at the chain's: {chain * 1e9 / xla:.0f}"
    )

    inserts = insert_times(train_cfg.buffer_size, train_cfg.env_steps_per_iteration)
    results["insert_seconds"] = inserts
    print(
        f"\nring buffer insert of {train_cfg.env_steps_per_iteration} transitions into {train_cfg.buffer_size:,}: "
        f"{inserts['10%'] * 1e3:.3f} ms at 10% full, {inserts['100%'] * 1e3:.3f} ms at 100% full"
    )
    results["where"] = measured_where()  # machine, load, code version
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
