"""The package's XLA:CPU flag: set at import (keeping the user's flags), optional, and in effect.

Every check runs in a fresh interpreter, because XLA reads XLA_FLAGS once, when JAX starts its backend.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from mjx_safe_sac.xla_flags import (
    DOTS_IN_XLA,
    FUSION_EMITTERS_OFF,
    OPT_OUT_VARIABLE,
    host_devices_flag,
    iteration_compiler_options,
    usable_cores,
)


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
    assert out["flags"] == f"{user} {FUSION_EMITTERS_OFF}"  # the user's device count is kept
    assert out["devices"] == 3  # XLA accepted both flags and the user's is in effect


def test_import_sets_the_flags_when_none_set() -> None:
    out = json.loads(run_python(REPORT_FLAGS))
    assert out["flags"] == f"{FUSION_EMITTERS_OFF} {host_devices_flag()}"
    assert out["devices"] == usable_cores()  # one XLA host device per usable core


def test_opt_out_leaves_xla_flags_alone() -> None:
    assert json.loads(run_python(REPORT_FLAGS, **{OPT_OUT_VARIABLE: "1"}))["flags"] is None
    user = "--xla_force_host_platform_device_count=2"
    out = json.loads(run_python(REPORT_FLAGS, XLA_FLAGS=user, **{OPT_OUT_VARIABLE: "1"}))
    assert out["flags"] == user


def test_user_choice_of_the_same_flag_is_respected() -> None:
    user = "--xla_cpu_use_fusion_emitters=true"
    assert json.loads(run_python(REPORT_FLAGS, XLA_FLAGS=user))["flags"] == f"{user} {host_devices_flag()}"
    both = f"{user} --xla_force_host_platform_device_count=1"
    out = json.loads(run_python(REPORT_FLAGS, XLA_FLAGS=both))
    assert out["flags"] == both and out["devices"] == 1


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


# Compile one small function with XLA's dump on: XLA writes, per compiled module, the debug options it
# compiled with and the kernels it emitted.
COMPILE_ONE = """
import mjx_safe_sac, jax, jax.numpy as jnp
jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cos(x).sum())(jnp.ones((64, 8))).block_until_ready()
print("compiled")
"""


def compiled_with(dump: Path, **env: str) -> tuple[str, set[str]]:
    """The debug options XLA compiled the function under, and the names of the kernels it emitted."""
    flags = f"--xla_dump_to={dump}"
    assert run_python(COMPILE_ONE, XLA_FLAGS=flags, **env) == "compiled"
    (options,) = dump.glob("*jit__lambda.debug_options")
    module = options.name.removesuffix(".debug_options")
    kernels = {p.name.removeprefix(module) for p in dump.glob(f"{module}*kernel*.ll")}
    return options.read_text(), kernels


def test_flag_is_in_effect(tmp_path: Path) -> None:
    """The flag reached XLA's compiler and changed what it emitted, without timing anything (the speed-up
    it buys is measured by bench/xla_flag_speedup.py)."""
    options, kernels = compiled_with(tmp_path / "package")
    assert "xla_cpu_use_fusion_emitters: false" in options.splitlines(), options
    default_options, default_kernels = compiled_with(tmp_path / "opt_out", **{OPT_OUT_VARIABLE: "1"})
    assert "xla_cpu_use_fusion_emitters" not in default_options, default_options
    assert kernels and default_kernels and kernels != default_kernels, (kernels, default_kernels)


REPORT_OPTIONS = """
import json, mjx_safe_sac
from mjx_safe_sac.xla_flags import iteration_compiler_options
print(json.dumps({c: iteration_compiler_options(c) for c in ("kinematic", "position")}))
"""


def test_kinematic_iterations_turn_the_emitters_back_on() -> None:
    """Only where the package turned the emitters off, and only for a program that never steps MJX. Every
    iteration runs its dots in XLA, unless the user set that flag or opted out."""
    on, dots = {"xla_cpu_use_fusion_emitters": True}, DOTS_IN_XLA
    assert json.loads(run_python(REPORT_OPTIONS)) == {"kinematic": {**dots, **on}, "position": dots}
    mine = json.loads(run_python(REPORT_OPTIONS, XLA_FLAGS=FUSION_EMITTERS_OFF))
    assert mine == {"kinematic": dots, "position": dots}
    ynn = "--xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_DOT"
    assert json.loads(run_python(REPORT_OPTIONS, XLA_FLAGS=ynn)) == {"kinematic": on, "position": {}}
    assert json.loads(run_python(REPORT_OPTIONS, **{OPT_OUT_VARIABLE: "1"})) == {
        "kinematic": {},
        "position": {},
    }


COMPILE_DOT = """
import json, mjx_safe_sac, jax, jax.numpy as jnp
from mjx_safe_sac.xla_flags import iteration_compiler_options
x = jnp.ones((256, 128))
f = lambda a: jnp.tanh(a @ a.T)
print(json.dumps([("ynn_fusion" in jax.jit(f, compiler_options=o).lower(x).compile().as_text())
                  for o in ({}, iteration_compiler_options("kinematic"))]))
"""


def test_iteration_dots_leave_ynnpack() -> None:
    """XLA:CPU gives a plain jit's dot to YNNPACK; an iteration's options keep it in XLA."""
    assert json.loads(run_python(COMPILE_DOT)) == [True, False]


COMPILE_WITH_OPTIONS = """
import mjx_safe_sac, jax, jax.numpy as jnp
from mjx_safe_sac.xla_flags import iteration_compiler_options
f = jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cos(x).sum(), compiler_options=iteration_compiler_options("kinematic"))
f(jnp.ones((64, 8))).block_until_ready()
print("compiled")
"""


def test_the_option_reaches_the_compiler(tmp_path: Path) -> None:
    out = run_python(COMPILE_WITH_OPTIONS, XLA_FLAGS=f"--xla_dump_to={tmp_path}")
    assert out == "compiled"
    (options,) = tmp_path.glob("*jit__lambda.debug_options")
    # The dump lists the options that differ from XLA's defaults: the package's "false" (which
    # test_flag_is_in_effect finds there) is gone, overridden for this program back to the default, on.
    lines = options.read_text().splitlines()
    assert "xla_cpu_use_fusion_emitters: false" not in lines and "xla_dump_to" in options.read_text(), lines


def test_iteration_computes_the_same_with_the_package_options() -> None:
    """One training iteration with updates, compiled three ways from the same state (the package's flag
    alone, the emitters on, and as train.py compiles it: the emitters on and the dots in XLA): the same
    agent and metrics to float32 rounding (the emitters change how elementwise ops are fused, XLA's dot
    the order of a matmul's sums, not what either computes)."""
    import jax
    import numpy as np

    import mjx_safe_sac  # noqa: F401
    from mjx_safe_sac.config import Config, SACConfig, TrainConfig
    from mjx_safe_sac.training.train import make_trainer

    train = TrainConfig(
        num_envs=8, steps_per_iteration=8, updates_per_step=0.25, warmup_steps=256, buffer_size=4096,
        early_env_steps=0, seed=1,
    )  # fmt: skip
    cfg = Config(sac=SACConfig(hidden_sizes=(32, 32), batch_size=64), train=train)
    trainer = make_trainer(cfg)
    off = jax.jit(trainer.iteration)
    on = jax.jit(trainer.iteration, compiler_options={"xla_cpu_use_fusion_emitters": True})
    # As train.py compiles it: the emitters on and the dots in XLA instead of YNNPACK.
    package = jax.jit(trainer.iteration, compiler_options=iteration_compiler_options("kinematic"))
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    for _ in range(6):  # past the warm-up, with a few updates done
        state, _, _ = off(state)
    (a, metrics_a, _) = off(state)
    assert float(metrics_a["learning"]) == 1.0
    for other in (on, package):
        b, metrics_b, _ = other(state)
        for x, y in zip(jax.tree.leaves((a, metrics_a)), jax.tree.leaves((b, metrics_b)), strict=True):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-5)
