"""XLA:CPU flags the package needs, applied before JAX starts its backend.

XLA:CPU's fusion emitters (on by default since jax 0.7.1) make loops with small dynamic updates 100-500x
slower; MJX's kinematics is a scan over the body tree, exactly that case (measured here: 100-500x on
jax 0.7.1 to 0.10.2; jax issues #31282, #31284). JAX reads ``XLA_FLAGS`` when it creates its first backend, so setting the
variable at package import works as long as no JAX computation has run yet.

It also makes one XLA host device per usable core (``--xla_force_host_platform_device_count``), so that
``experiments.py`` spreads its seeds over the whole machine with no flag. A one-device run is the same
program with or without them, bit for bit (``train.py --devices 1``, the default; measured no slower), and
on a GPU machine they are CPU devices, which ``jax.devices()`` does not list (it lists the GPUs).

Set ``MJX_SAFE_SAC_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` exactly as you set it; a flag you set
yourself, either way, is kept as you set it.

A training iteration that never steps MJX (kinematic control, the default: ``envs/kinematics.py`` computes
the arm's chain itself) compiles with the fusion emitters back on (``iteration_compiler_options``): the
default iteration, env steps and updates together, runs 1.18x faster that way (docs/performance.md).
Position control's iteration steps ``mjx.step`` and keeps them off, and so does every program when the
flag was yours. Every training iteration on CPU also runs its dots in XLA rather than YNNPACK, so that
they use every core (``DOTS_IN_XLA``).
"""

from __future__ import annotations

import os
from typing import Any

FUSION_EMITTERS_OFF = "--xla_cpu_use_fusion_emitters=false"
OPT_OUT_VARIABLE = "MJX_SAFE_SAC_KEEP_XLA_FLAGS"
HOST_DEVICES = "--xla_force_host_platform_device_count"


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


# Whether apply_xla_flags turned the fusion emitters off itself (so a program may turn them back on).
_emitters_off_by_package = False


# XLA:CPU hands each dot and reduction to YNNPACK by default (LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT and _REDUCE),
# which runs each on one thread; with none handed over, XLA runs the dots itself (Eigen's matmul), spread
# over the cores. A training iteration is mostly small dots (bench/update_profile.py): on 2 cores the
# default iteration ran 1.46x faster (bench/train_throughput.py), on one core the same (docs/performance.md).
# What it computes differs by float32 rounding (tests/test_xla_flag.py), and not with the thread count.
DOTS_IN_XLA = {"xla_cpu_experimental_ynn_fusion_type": ""}


def iteration_compiler_options(control: str) -> dict[str, Any]:
    """``jax.jit(..., compiler_options=...)`` for a training iteration under ``control``, on CPU (other
    backends get none): the dots run by XLA (``DOTS_IN_XLA``) unless the user set that flag or opted out of
    the package's flags; and the fusion emitters on where the program does not step MJX
    (``"kinematic"``) and the package, not the user, turned them off."""
    import jax

    if jax.default_backend() != "cpu":
        return {}
    options: dict[str, Any] = {}
    if not _opted_out() and not any(name in os.environ.get("XLA_FLAGS", "") for name in DOTS_IN_XLA):
        options.update(DOTS_IN_XLA)
    if control == "kinematic" and _emitters_off_by_package:
        options["xla_cpu_use_fusion_emitters"] = True
    return options


def _opted_out() -> bool:
    """Whether the user asked the package to leave XLA's flags and options alone (OPT_OUT_VARIABLE)."""
    return os.environ.get(OPT_OUT_VARIABLE, "").strip().lower() in ("1", "true", "yes")


def host_devices_flag() -> str:
    return f"{HOST_DEVICES}={usable_cores()}"


def apply_xla_flags() -> bool:
    """Append the package's flags to ``XLA_FLAGS`` (never overwriting user flags).

    Returns True when the flag is in ``XLA_FLAGS`` after the call.
    """
    if _opted_out():
        return FUSION_EMITTERS_OFF in os.environ.get("XLA_FLAGS", "")
    current = os.environ.get("XLA_FLAGS", "")
    # A user who set a flag either way has decided; respect it.
    added = [
        flag
        for name, flag in (
            ("xla_cpu_use_fusion_emitters", FUSION_EMITTERS_OFF),
            (HOST_DEVICES, host_devices_flag()),
        )
        if name.lstrip("-") not in current
    ]
    if added:
        os.environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    global _emitters_off_by_package
    _emitters_off_by_package = _emitters_off_by_package or FUSION_EMITTERS_OFF in added
    if FUSION_EMITTERS_OFF in added:
        if backend_started():
            import warnings

            warnings.warn(
                "mjx_safe_sac was imported after JAX started its backend, so "
                f"{FUSION_EMITTERS_OFF} has no effect and MJX on CPU will be very slow: "
                "import mjx_safe_sac before running any JAX computation.",
                stacklevel=3,
            )
    return FUSION_EMITTERS_OFF in os.environ.get("XLA_FLAGS", "")


def backend_started() -> bool:
    """Whether JAX has already created a backend (after which XLA_FLAGS changes have no effect)."""
    import sys

    xb = sys.modules.get("jax._src.xla_bridge")
    if xb is None:
        return False
    return bool(xb.backends_are_initialized())
