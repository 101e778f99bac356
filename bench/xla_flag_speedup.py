"""How much the package's XLA:CPU flag speeds up MJX kinematics: a compiled ``lax.scan`` of batched
``mjx.kinematics`` (64 envs, 5 steps), the median of a few timed calls, in two fresh interpreters, one
with the flag (the package's default) and one without (``MJX_SAFE_SAC_KEEP_XLA_FLAGS=1``).

    python bench/xla_flag_speedup.py

(This was the timing assertion of tests/test_xla_flag.py; the test now checks the flag reached XLA's
compiler without timing anything. Measured on this project's 2-core machine: ~100-500x.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

TIMING = """
import json, time
import mjx_safe_sac
import jax, jax.numpy as jnp, mujoco
from mujoco import mjx
from mjx_safe_sac.config import SCENE_XML

model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
mx = mjx.put_model(model)
data0 = mjx.make_data(mx)
data = jax.vmap(lambda q: data0.replace(qpos=q))(jnp.zeros((64, model.nq)))

@jax.jit
def roll(d):
    def body(d, _):
        d = jax.vmap(lambda x: mjx.kinematics(mx, x))(d.replace(qpos=d.qpos + 0.01))
        return d, d.xpos[:, -1].sum()
    return jax.lax.scan(body, d, None, length=5)

# Twice before timing: a state built by eager ops has uncommitted shardings, so the second call
# compiles again.
for _ in range(2):
    data, out = roll(data)
    out.block_until_ready()
times = []
for _ in range(3):
    t = time.perf_counter()
    data, out = roll(data)
    out.block_until_ready()
    times.append(time.perf_counter() - t)
print(json.dumps(sorted(times)[len(times) // 2]))
"""


def seconds_per_call(**env: str) -> float:
    child = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MJX_SAFE_SAC_KEEP_XLA_FLAGS")}
    child.update(env, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    result = subprocess.run(
        [sys.executable, "-c", TIMING], env=child, capture_output=True, text=True, check=True, timeout=1800
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    with_flag = seconds_per_call()
    without = seconds_per_call(MJX_SAFE_SAC_KEEP_XLA_FLAGS="1")
    print(f"with the flag: {with_flag * 1e3:.2f} ms per call; without: {without * 1e3:.2f} ms")
    print(f"speed-up: {without / with_flag:.0f}x")


if __name__ == "__main__":
    main()
