"""Would the three critics run faster as one ensemble? The critics' share of an update (forward and backward
of the twin reward critics and the cost critic on one batch, each regressed on its own target), timed in
three forms on this machine's XLA:CPU:

- ``separate``: the project's own critics (``agents.losses.networks``: the twin critic and the cost critic,
  flax modules, one matmul per layer each), as the update runs them;
- ``batched``: the three stacked, one batched matmul (``einsum`` over the ensemble axis) per layer;
- ``wide_first``: the first layer as one wide matmul (the three share their input), then batched.

Each form runs ``--steps`` gradient steps in one compiled ``lax.scan``; the forms alternate over
``--rounds`` rounds and the median per step is reported, with each form's ratio to ``separate``. The three
compute the same outputs from the same weights (the stacked forms' weights are the flax critics', checked
before timing).

    python bench/critic_ensemble.py --json docs/results/critic_ensemble/critic_ensemble.json

Run it alone on the machine: the JSON records the load average beside the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX compiles anything)
from mjx_safe_sac.agents.losses import networks
from mjx_safe_sac.config import Config
from mjx_safe_sac.envs import task
from mjx_safe_sac.training.experiment_runner import cpu_info

CRITICS = 3  # the twin reward critics and the cost critic


def stack(critic_params: dict, cost_params: dict) -> list[tuple[jax.Array, jax.Array]]:
    """The three critics' weights as (weights (3, in, out), biases (3, out)) per layer: the twin critic's two
    MLPs, then the cost critic's."""
    mlps = [critic_params["params"][f"MLP_{i}"] for i in range(2)] + [cost_params["params"]["MLP_0"]]
    layers = sorted(mlps[0], key=lambda name: int(name.split("_")[-1]))  # Dense_0, Dense_1, ...
    return [
        (jnp.stack([m[layer]["kernel"] for m in mlps]), jnp.stack([m[layer]["bias"] for m in mlps]))
        for layer in layers
    ]


def make_separate(nets, obs_size: int):
    """The project's critics on an (obs, action) batch given as one array: (3, batch)."""

    def separate(params, x):
        obs, action = x[:, :obs_size], x[:, obs_size:]
        q = nets.critic.apply(params["critic"], obs, action)  # (2, batch)
        qc = nets.cost_critic.apply(params["cost"], obs, action)  # (batch,)
        return jnp.concatenate([q, qc[None]])

    return separate


def batched(params, x):
    h = jnp.broadcast_to(x, (CRITICS, *x.shape))
    for j, (w, b) in enumerate(params):
        h = jnp.einsum("nbi,nio->nbo", h, w) + b[:, None]
        h = jax.nn.relu(h) if j < len(params) - 1 else h
    return h[..., 0]


def wide_first(params, x):
    (w0, b0), rest = params[0], params[1:]
    width = w0.shape[-1]
    wide = jnp.concatenate(list(w0), axis=1)  # (in, 3 width): one matmul for the shared input
    h = jax.nn.relu(x @ wide + b0.reshape(-1)).reshape(x.shape[0], CRITICS, width).transpose(1, 0, 2)
    for j, (w, b) in enumerate(rest):
        h = jnp.einsum("nbi,nio->nbo", h, w) + b[:, None]
        h = jax.nn.relu(h) if j < len(rest) - 1 else h
    return h[..., 0]


def compiled_steps(form, x, targets, steps: int):
    def loss(params):
        return jnp.sum(jnp.mean((form(params, x) - targets) ** 2, axis=-1))

    def body(params, _):
        grads = jax.grad(loss)(params)
        return jax.tree.map(lambda p, g: p - 1e-4 * g, params, grads), None

    return jax.jit(lambda params: jax.lax.scan(body, params, None, length=steps)[0])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="gradient steps per timed call")
    parser.add_argument("--rounds", type=int, default=7, help="timed calls per form, alternating")
    parser.add_argument("--json", type=Path, help="where to write the figures")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be at least 1")

    cfg = Config()
    obs_size = task.env_observation_size(cfg.env)
    action_size = len(cfg.env.home_qpos)
    batch = cfg.sac.batch_size
    nets = networks(cfg.sac, action_size)
    k_critic, k_cost, k_x, k_y = jax.random.split(jax.random.PRNGKey(0), 4)
    obs, action = jnp.zeros((1, obs_size)), jnp.zeros((1, action_size))
    flax_params = {
        "critic": nets.critic.init(k_critic, obs, action),
        "cost": nets.cost_critic.init(k_cost, obs, action),
    }
    stacked = stack(flax_params["critic"], flax_params["cost"])
    sizes = [obs_size + action_size, *cfg.sac.hidden_sizes, 1]
    x = jax.random.normal(k_x, (batch, sizes[0]))
    targets = jax.random.normal(k_y, (CRITICS, batch))

    forms = {"separate": make_separate(nets, obs_size), "batched": batched, "wide_first": wide_first}
    params = {"separate": flax_params, "batched": stacked, "wide_first": stacked}
    reference = forms["separate"](flax_params, x)
    for name, form in forms.items():
        gap = float(jnp.max(jnp.abs(form(params[name], x) - reference)))
        if gap > 1e-5:
            print(f"error: {name} computes other outputs than separate (max gap {gap:g})", file=sys.stderr)
            return 1

    calls = {name: compiled_steps(form, x, targets, args.steps) for name, form in forms.items()}
    for name, call in calls.items():
        jax.block_until_ready(call(params[name]))
    times: dict[str, list[float]] = {name: [] for name in forms}
    for _ in range(args.rounds):
        for name, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call(params[name]))
            times[name].append(time.perf_counter() - start)
    per_step = {name: float(np.median(t)) / args.steps for name, t in times.items()}
    result = {
        "what": "forward and backward of the three critics on one batch, per gradient step",
        "batch": batch,
        "layer_sizes": sizes,
        "steps_per_call": args.steps,
        "rounds": args.rounds,
        "ms_per_step": {k: 1000 * v for k, v in per_step.items()},
        "speedup_vs_separate": {k: per_step["separate"] / v for k, v in per_step.items()},
        "load_average": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        **cpu_info(),
    }
    for name in forms:
        print(
            f"{name:>10}: {result['ms_per_step'][name]:.3f} ms per step, "
            f"{result['speedup_vs_separate'][name]:.2f}x separate's rate"
        )
    print(f"load average {result['load_average'][0]:.2f} over {os.cpu_count()} cores")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
