"""XLA:CPU flags the package needs, applied before JAX starts its backend.

XLA:CPU's fusion emitters (on by default since jax 0.7.1) make loops with small dynamic updates 100-500x
slower; MJX's kinematics is a scan over the body tree, exactly that case (measured here: 100-500x on
jax 0.7.1 to 0.10.2; jax issues #31282, #31284). JAX reads ``XLA_FLAGS`` when it creates its first backend, so setting the
variable at package import works as long as no JAX computation has run yet.

Set ``MJX_SAFE_SAC_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` exactly as you set it.
"""

from __future__ import annotations

import os

FUSION_EMITTERS_OFF = "--xla_cpu_use_fusion_emitters=false"
OPT_OUT_VARIABLE = "MJX_SAFE_SAC_KEEP_XLA_FLAGS"


def apply_xla_flags() -> bool:
    """Append the package's flags to ``XLA_FLAGS`` (never overwriting user flags).

    Returns True when the flag is in ``XLA_FLAGS`` after the call.
    """
    if os.environ.get(OPT_OUT_VARIABLE, "").strip().lower() in ("1", "true", "yes"):
        return FUSION_EMITTERS_OFF in os.environ.get("XLA_FLAGS", "")
    current = os.environ.get("XLA_FLAGS", "")
    # A user who set the flag either way has decided; respect it.
    if "xla_cpu_use_fusion_emitters" not in current:
        os.environ["XLA_FLAGS"] = f"{current} {FUSION_EMITTERS_OFF}".strip()
        if backend_started():
            import warnings

            warnings.warn(
                "mjx_safe_sac was imported after JAX started its backend, so "
                f"{FUSION_EMITTERS_OFF} has no effect and MJX on CPU will be very slow: "
                "import mjx_safe_sac before running any JAX computation.",
                stacklevel=3,
            )
    return FUSION_EMITTERS_OFF in os.environ["XLA_FLAGS"]


def backend_started() -> bool:
    """Whether JAX has already created a backend (after which XLA_FLAGS changes have no effect)."""
    import sys

    xb = sys.modules.get("jax._src.xla_bridge")
    if xb is None:
        return False
    return bool(xb.backends_are_initialized())
