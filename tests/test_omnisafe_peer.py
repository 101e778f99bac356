"""bench/omnisafe_peer.py without OmniSafe: the MLP forward pass its actor's weights run through is our
actor's deterministic policy, and bad arguments stop before anything is trained."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_safe_sac.agents.networks import deterministic_action, make_networks
from mjx_safe_sac.envs import task

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "omnisafe_peer.py"
SPEC = importlib.util.spec_from_file_location("omnisafe_peer", SCRIPT)
peer = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(peer)


def test_the_mlp_forward_pass_is_our_deterministic_policy():
    obs_size = 48
    actor = make_networks(task.ACTION_SIZE, (32, 16)).actor
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, obs_size)))
    obs = jax.random.normal(jax.random.PRNGKey(1), (1000, obs_size))
    layers = jax.tree_util.tree_leaves(
        params["params"], is_leaf=lambda x: isinstance(x, dict) and "kernel" in x
    )
    weights = [(layer["kernel"], layer["bias"]) for layer in layers]
    assert [w.shape for w, _ in weights] == [(obs_size, 32), (32, 16), (16, 2 * task.ACTION_SIZE)]
    ours = deterministic_action(actor, params, obs)
    theirs = peer.mlp_policy(weights, obs, None)
    np.testing.assert_allclose(np.asarray(theirs), np.asarray(ours), atol=1e-6)


def test_too_few_steps_is_a_one_line_error(tmp_path):
    out = tmp_path / "peer.json"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--json", str(out), "--steps", "100"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "--steps 100" in proc.stderr.strip().splitlines()[-1]
    assert not out.exists()
