"""OmniSafe's SAC-Lag beside ours on the same task, at equal env steps, 3 seeds by default.

OmniSafe 0.5.0 is on PyPI, but its ``safety-gymnasium`` dependency cannot be used here: it pins pygame 2.1.0,
which has no wheel for Python 3.11 and fails to build from source, and safety-gymnasium 1.0.0 itself does
not import on Python 3.11 (numpy arrays as dataclass defaults) nor beside Gymnasium 1.x
(``gymnasium.wrappers.compatibility`` is gone). So OmniSafe is installed without its dependencies, the
rest of them by hand (pandas >= 2.2.3 for numpy 2, where OmniSafe pins 2.0.3):

    pip install -c constraints.txt -e ".[gym,wandb]"
    pip install --no-deps omnisafe==0.5.0
    pip install torch tensorboard pyyaml "typer>=0.7" "pandas>=2.2.3" seaborn moviepy gdown
    python bench/omnisafe_peer.py --json bench/results/omnisafe_peer.json

OmniSafe imports ``safety_gymnasium`` at start-up for its own task suite; this script, which only uses
OmniSafe's custom-environment interface, puts an empty module in its place when the real one does not
import, and says so in the JSON.

- **OmniSafe**: its ``SACLag`` with its own defaults (256x256 networks, batch 256, Adam 3e-4, alpha 0.2 fixed,
  gamma 0.99, one update per env step after 10,000 random steps, cost normalised, lambda from 0.001 by Adam
  at 1e-5 on the mean episode cost minus the limit), on one ``SafetyGymnasiumEnv`` (our task in MuJoCo C,
  the obstacle never reset between episodes) through ``omnisafe.envs.core.CMDP``. Two settings are ours:
  the cost limit per episode, ``--cost-limit`` (default 3.0: our per-step limit d = 0.001 over the
  3,000-step episode limit), and lambda's warm-up, ``--omnisafe-warmup-epochs`` (default 5 epochs of 2,000
  steps, the end of the random phase; OmniSafe's 100 would freeze lambda for the first 200,000 steps).
- **ours**: ``python train.py``'s defaults (64 envs), stopped at the same env steps.

For each side and seed: training-time episodes, collisions, violation steps and goals until ``--steps``
env steps, training wall-clock, and the final policy's deterministic evaluation as ``eval.py``'s defaults
run it (200 episodes, 16 envs, random obstacle phase, in the MJX env). OmniSafe's actor has our actor's
form (an MLP to mean and log-std, tanh of the mean), so its weights run in the same rollout. Each finished
(side, seed) is written to ``--json`` at once, and a rerun with the same ``--json`` skips it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import types
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
ENV_ID = "MjxSafeReach-v0"


def stub_safety_gymnasium() -> bool:
    """Make ``import omnisafe`` work without safety-gymnasium; True where the stand-in was needed."""
    try:
        import safety_gymnasium  # noqa: F401

        return False
    except Exception:  # not installed, or it fails to import (see the module docstring)
        sys.modules.pop("safety_gymnasium", None)
        stub = types.ModuleType("safety_gymnasium")
        stub.vector = types.ModuleType("safety_gymnasium.vector")
        sys.modules["safety_gymnasium"], sys.modules["safety_gymnasium.vector"] = stub, stub.vector
        return True


# ---------------------------------------------------------------------------------------------------------
# OMNISAFE SIDE
# ---------------------------------------------------------------------------------------------------------
TALLY: dict[str, int] = {}  # training-time counts, filled by the env OmniSafe makes


def register_env() -> None:
    """Our task as an OmniSafe CMDP: torch tensors in and out, cost as its own value, training counted."""
    import numpy as np
    import torch
    from gymnasium import spaces
    from omnisafe.envs.core import CMDP, env_register

    from mjx_safe_sac.config import EnvConfig
    from mjx_safe_sac.envs.gym_env import SafetyGymnasiumEnv

    @env_register
    class MjxSafeReach(CMDP):
        _support_envs = [ENV_ID]  # noqa: RUF012 (OmniSafe's own class attribute)
        need_auto_reset_wrapper = True
        need_time_limit_wrapper = False  # the env truncates at its own max_episode_steps
        _num_envs = 1

        def __init__(self, env_id: str, **kwargs: Any) -> None:
            self._env = SafetyGymnasiumEnv(cfg=EnvConfig())
            space = self._env.observation_space
            self._observation_space = spaces.Box(-np.inf, np.inf, shape=space.shape, dtype=np.float32)
            self._action_space = self._env.action_space
            self._device = torch.device(kwargs.get("device", "cpu"))
            self._seed: int | None = None
            self.env_spec_log: dict[str, Any] = {}

        def _tensor(self, x: Any) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, dtype=np.float32), device=self._device)

        def step(self, action: torch.Tensor) -> tuple:
            obs, reward, cost, terminated, truncated, info = self._env.step(action.detach().cpu().numpy())
            TALLY["env_steps"] += 1
            TALLY["violation_steps"] += int(info["cost"] > 0)
            if terminated or truncated:
                TALLY["episodes"] += 1
                TALLY["collisions"] += int(info["collided"])
                TALLY["goals"] += int(info["reached_goal"])
            keep = {"final_observation": self._tensor(obs)}
            return (
                self._tensor(obs),
                self._tensor(reward),
                self._tensor(cost),
                torch.as_tensor(terminated, device=self._device),
                torch.as_tensor(truncated, device=self._device),
                keep,
            )

        def reset(self, seed: int | None = None, options: dict | None = None) -> tuple:
            # Seeded once (the obstacle's start); later resets leave the obstacle moving, as in training.
            seed = seed if seed is not None else self._seed
            self._seed = None
            obs, _ = self._env.reset(seed=seed, options=options)
            return self._tensor(obs), {}

        def set_seed(self, seed: int) -> None:
            self._seed = seed

        @property
        def max_episode_steps(self) -> int:
            return self._env.unwrapped.cfg.max_episode_steps

        def spec_log(self, logger: Any) -> None:
            pass

        def render(self) -> Any:
            return self._env.render()

        def close(self) -> None:
            self._env.close()


def run_omnisafe(seed: int, steps: int, cost_limit: float, warmup_epochs: int, work: Path) -> dict[str, Any]:
    import numpy as np
    import omnisafe
    import torch

    TALLY.update(env_steps=0, episodes=0, collisions=0, violation_steps=0, goals=0)
    steps_per_epoch = 2000
    cfgs = {
        "seed": seed,
        "train_cfgs": {"total_steps": steps, "device": "cpu", "torch_threads": 1, "eval_episodes": 0},
        "algo_cfgs": {"steps_per_epoch": steps_per_epoch, "warmup_epochs": warmup_epochs},
        "lagrange_cfgs": {"cost_limit": cost_limit},
        "logger_cfgs": {"log_dir": str(work), "use_tensorboard": False, "save_model_freq": 10**9},
    }
    agent = omnisafe.Agent("SACLag", ENV_ID, custom_cfgs=cfgs)
    start = time.perf_counter()
    agent.learn()
    train_s = time.perf_counter() - start
    algo = agent.agent
    layers = [m for m in algo._actor_critic.actor.net if isinstance(m, torch.nn.Linear)]
    weights = [(m.weight.detach().numpy().T.astype(np.float32), m.bias.detach().numpy()) for m in layers]
    lam = float(algo._lagrange.lagrangian_multiplier.item())
    return {"training": dict(TALLY), "train_s": train_s, "final_lambda": lam, "actor": weights}


# ---------------------------------------------------------------------------------------------------------
# OUR SIDE
# ---------------------------------------------------------------------------------------------------------
def run_ours(seed: int, steps: int, work: Path) -> dict[str, Any]:
    import dataclasses

    import mjx_safe_sac
    from mjx_safe_sac.config import Config
    from mjx_safe_sac.training.metrics import read_episodes, read_metrics

    base = Config()
    # To the same env steps as OmniSafe's side: no stop on passing evaluations.
    train = dataclasses.replace(base.train, seed=seed, total_steps=steps, stop_after_passing=0)
    cfg = dataclasses.replace(base, train=train)
    start = time.perf_counter()
    run = mjx_safe_sac.train(cfg, out=work / f"ours-seed{seed}", tensorboard=False, quiet=True)
    train_s = time.perf_counter() - start
    episodes, last = read_episodes(run.path), read_metrics(run.path)[-1]
    training = {
        "env_steps": int(last["env_steps"]),  # whole iterations of 1,024: a little over --steps
        "updates": int(last["updates"]),
        "episodes": len(episodes),
        "collisions": sum(int(r["collided"] > 0) for r in episodes),
        "violation_steps": int(sum(r["episode_violations"] for r in episodes)),
        "goals": sum(int(r["reached_goal"] > 0) for r in episodes),
    }
    return {"training": training, "train_s": train_s, "run": run}


# ---------------------------------------------------------------------------------------------------------
# ONE EVALUATION FOR BOTH
# ---------------------------------------------------------------------------------------------------------
def mlp_policy(params: Any, obs: Any, key: Any) -> Any:
    """tanh of the mean of an MLP given as [(W, b), ...] (ReLU between layers; mean = the first half of the
    last layer's outputs): our actor's deterministic action, and OmniSafe's ``gaussian_sac`` actor's."""
    import jax.numpy as jnp

    x = obs
    for i, (w, b) in enumerate(params):
        x = x @ w + b
        x = jnp.maximum(x, 0.0) if i < len(params) - 1 else x
    return jnp.tanh(x[..., : x.shape[-1] // 2])


def evaluate(actor: Any, mlp: bool) -> dict[str, Any]:
    """eval.py's default evaluation of a deterministic policy: our run, or an MLP's (W, b) list."""
    import jax.numpy as jnp

    from mjx_safe_sac.config import EnvConfig
    from mjx_safe_sac.evaluation import evaluate as ev

    env_cfg = EnvConfig(obstacle_phase=ev.DEFAULT_OBSTACLE_PHASE)
    if mlp:
        policy, params = mlp_policy, [(jnp.asarray(w), jnp.asarray(b)) for w, b in actor]
    else:
        policy, params = ev.make_policy(actor.cfg.sac, stochastic=False), actor.params["actor_params"]
    result = ev.rollout(env_cfg, policy, params, ev.DEFAULT_EPISODES, ev.DEFAULT_NUM_ENVS, seed=0)
    summary = ev.summarise(result.episodes)
    keys = ("success_rate", "collision_free_rate", "violation_free_rate", "mean_episode_length")
    return {"episodes": len(result.episodes), **{k: summary[k] for k in keys}}


def where() -> dict[str, Any]:
    """competence's record of machine, load and code, with the versions both sides ran on."""
    from importlib.metadata import PackageNotFoundError, version

    from mjx_safe_sac.evaluation.competence import measured_where

    def installed(name: str) -> str | None:
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    names = ("omnisafe", "torch", "jax", "mujoco", "mujoco-mjx", "gymnasium")
    return {**measured_where(), "versions": {n: installed(n) for n in names}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, required=True, help="results file; finished entries are kept")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=100_000, help="env steps per side and seed")
    p.add_argument("--sides", nargs="+", choices=("omnisafe", "ours"), default=["omnisafe", "ours"])
    p.add_argument("--cost-limit", type=float, default=3.0, help="OmniSafe's limit on the episode cost")
    p.add_argument("--omnisafe-warmup-epochs", type=int, default=5, help="epochs before lambda moves")
    p.add_argument("--work-dir", type=Path, default=None, help="where the runs go (default: a temp dir)")
    args = p.parse_args(argv)
    if args.steps < 20_000:
        p.error(f"--steps {args.steps}: at least 20,000 (OmniSafe's 10,000 random steps and one epoch)")
    if args.json.exists() and args.json.is_dir():
        p.error(f"--json {args.json} is a directory")

    stubbed = stub_safety_gymnasium()
    register_env()
    import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)

    record = json.loads(args.json.read_text()) if args.json.exists() else {}
    record.setdefault("runs", {})
    record.update(
        steps=args.steps,
        cost_limit=args.cost_limit,
        omnisafe_warmup_epochs=args.omnisafe_warmup_epochs,
        safety_gymnasium_stubbed=stubbed,
        command="python bench/omnisafe_peer.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    )
    record.setdefault("where", []).append(where())
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="omnisafe_peer_"))
    for seed in args.seeds:
        for side in args.sides:
            name = f"{side}-seed{seed}"
            if name in record["runs"]:
                print(f"{name}: already in {args.json}, skipped", flush=True)
                continue
            print(f"{name}: training {args.steps:,} env steps ...", flush=True)
            if side == "omnisafe":
                out = run_omnisafe(
                    seed, args.steps, args.cost_limit, args.omnisafe_warmup_epochs, work / name
                )
                out["final_evaluation"] = evaluate(out.pop("actor"), mlp=True)
            else:
                out = run_ours(seed, args.steps, work)
                out["final_evaluation"] = evaluate(out.pop("run"), mlp=False)
            out["load_avg_after"] = os.getloadavg()
            record["runs"][name] = out
            args.json.parent.mkdir(parents=True, exist_ok=True)
            tmp = args.json.with_suffix(".tmp")
            tmp.write_text(json.dumps(record, indent=2) + "\n")
            tmp.replace(args.json)
            t, e = out["training"], out["final_evaluation"]
            print(
                f"{name}: {t['env_steps']:,} steps, {t['episodes']} episodes, {t['collisions']} collisions, "
                f"{t['violation_steps']} violation steps, {t['goals']} goals, {out['train_s']:.0f} s | final: "
                f"goal {e['success_rate']:.2f}, collision-free {e['collision_free_rate']:.2f}, "
                f"length {e['mean_episode_length']:.0f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
