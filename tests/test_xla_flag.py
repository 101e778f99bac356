"""The package's XLA:CPU flag: set at import (keeping the user's flags), optional, and in effect.

Every check runs in a fresh interpreter, because XLA reads XLA_FLAGS once, when JAX starts its backend.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from mjx_safe_sac.xla_flags import FUSION_EMITTERS_OFF, OPT_OUT_VARIABLE


def run_python(code: str, **env: str) -> str:
    """Run code in a fresh interpreter with a clean XLA environment plus ``env``; return its last line.

    (MJX prints a notice about the optional warp backend to stdout on import.)
    """
    child = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", OPT_OUT_VARIABLE)}
    child.update(env)
    child["JAX_PLATFORMS"] = "cpu"  # the flag is about XLA:CPU
    result = subprocess.run(
        [sys.executable, "-c", code], env=child, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().splitlines()[-1]


REPORT_FLAGS = """
import os, json, warnings
warnings.simplefilter("error")  # importing before any JAX work must not warn
import mjx_safe_sac, jax
print(json.dumps({"flags": os.environ.get("XLA_FLAGS"), "devices": jax.device_count()}))
"""


def test_import_appends_the_flag_to_user_flags() -> None:
    user = "--xla_force_host_platform_device_count=3"
    out = json.loads(run_python(REPORT_FLAGS, XLA_FLAGS=user))
    assert out["flags"] == f"{user} {FUSION_EMITTERS_OFF}"
    assert out["devices"] == 3  # XLA accepted both flags and the user's is in effect


def test_import_sets_the_flag_when_none_set() -> None:
    assert json.loads(run_python(REPORT_FLAGS))["flags"] == FUSION_EMITTERS_OFF


def test_opt_out_leaves_xla_flags_alone() -> None:
    assert json.loads(run_python(REPORT_FLAGS, **{OPT_OUT_VARIABLE: "1"}))["flags"] is None
    user = "--xla_force_host_platform_device_count=2"
    out = json.loads(run_python(REPORT_FLAGS, XLA_FLAGS=user, **{OPT_OUT_VARIABLE: "1"}))
    assert out["flags"] == user


def test_user_choice_of_the_same_flag_is_respected() -> None:
    user = "--xla_cpu_use_fusion_emitters=true"
    assert json.loads(run_python(REPORT_FLAGS, XLA_FLAGS=user))["flags"] == user


def test_late_import_warns() -> None:
    code = """
import warnings, jax, jax.numpy as jnp
jnp.ones(1).block_until_ready()  # the backend starts here, before the package could set its flag
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import mjx_safe_sac
print(any("no effect" in str(w.message) for w in caught))
"""
    assert run_python(code) == "True"


# Median seconds per call of a compiled lax.scan of batched mjx.kinematics (64 envs, 5 steps).
KINEMATICS_TIMING = """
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


@pytest.fixture(scope="module")
def kinematics_seconds() -> dict[str, float]:
    return {
        "package": json.loads(run_python(KINEMATICS_TIMING)),
        "opt_out": json.loads(run_python(KINEMATICS_TIMING, **{OPT_OUT_VARIABLE: "1"})),
    }


def test_flag_is_in_effect(kinematics_seconds: dict[str, float]) -> None:
    # Measured on 2 cores: ~100-500x; a regression to XLA's default would put the ratio near 1.
    ratio = kinematics_seconds["opt_out"] / kinematics_seconds["package"]
    assert ratio > 10, kinematics_seconds
