"""A short real training run where costs come from the first step: the obstacle stands still 0.27 m beside
the home flange, so the wrist and flange points start every episode inside H (not inside O) and the upper
arm's centre of mass, 0.8 m away, never gets near. Shared by the tests that check what the trainer does with
costs (penalizers, cost batches, per-link multipliers)."""

import jax

from mjx_safe_sac.config import Config, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.training.train import make_trainer

OBSTACLE_CENTRE = (-0.513, 0.896, 0.237)
ENV = EnvConfig(
    max_episode_steps=40,
    obstacle_speed=0.0,
    obstacle_start_offset=tuple(c - g for c, g in zip(OBSTACLE_CENTRE, EnvConfig().goal)),
)
# 8 envs, one update per vector step: 4 iterations are 256 env steps, 128 of warm-up, then 16 updates.
TRAIN = TrainConfig(
    num_envs=8, steps_per_iteration=8, updates_per_step=1.0, buffer_size=4096, warmup_steps=128
)


def run(sac: SACConfig, iterations: int = 4):
    """Train ``iterations`` iterations from seed 0; returns (config, final state, last metrics)."""
    cfg = Config(env=ENV, sac=sac, train=TRAIN)
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    iteration = jax.jit(trainer.iteration)
    for _ in range(iterations):
        state, metrics, _ = iteration(state)
    return cfg, state, metrics
