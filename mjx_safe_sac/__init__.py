"""mjx_safe_sac: safe soft actor-critic for a UR5 reaching past a moving obstacle, in JAX/MJX."""

# Must run before anything creates a JAX backend: see xla_flags.py.
from mjx_safe_sac.xla_flags import apply_xla_flags as _apply_xla_flags

_apply_xla_flags()

__version__ = "0.17.0"


# The Python API (mjx_safe_sac/api.py); importing it starts no JAX backend.
from mjx_safe_sac.api import load_policy, train  # noqa: E402

__all__ = ["load_policy", "train"]
