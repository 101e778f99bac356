"""What the learner learns from: a transition, or a batch of them (leading axes).

The replay buffer (``training/replay.py``) stores them and the losses (``losses.py``) read them; it lives
here, under agents/, so that the agent needs nothing of training.
"""

from __future__ import annotations

from typing import NamedTuple

import jax


class Transition(NamedTuple):
    obs: jax.Array  # (..., obs_size)
    action: jax.Array  # (..., action_size)
    reward: jax.Array  # (...)
    cost: jax.Array  # (...), or (..., 6) per-link costs under per_link_lambda
    next_obs: jax.Array  # (..., obs_size), the observation reached, before any auto-reset
    terminal: jax.Array  # (...) 1.0 where the episode ended as terminal (not on truncation)
