"""What XLA sees in the test processes and the subprocesses they start; imported by conftest.py before
JAX starts, so that JAX and every subprocess read it.

- XLA's backend (LLVM) optimisation off, ``--xla_backend_optimization_level=0``: the same HLO programs, so
  the same computation, compiled faster. Compiling is most of the suite's time: the whole suite took
  25 min 39 s with the flag against 54 min 28 s without (2026-12-21, this project's 2-core machine). What
  ``train.py`` runs and what the benchmarks time is XLA's default, optimised build; a caller who sets
  ``xla_backend_optimization_level`` in ``XLA_FLAGS`` (to 3, say, to test the optimised build) is followed.
- A persistent XLA compilation cache for the whole session (a fresh temporary directory, removed at exit,
  inherited by the subprocesses the tests start): many tests build the same tiny training programs, and a
  program loaded from the cache is the same executable, so the same numbers. ``JAX_COMPILATION_CACHE_DIR``
  set by the caller is kept. Under pytest-xdist (the README's test command) the controlling process sets
  it before it starts the workers, so they share one cache.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

OPT_FLAG = "--xla_backend_optimization_level=0"
# ``jax.jit(..., compiler_options=OPTIMISED)``: XLA's default level for one program, for a test whose claim
# is that two different programs give the same bits (tests/test_cost_noise.py: noise on, the true cost and
# observation unchanged). That holds in the optimised build users run; at level 0 the two programs round
# differently in the last bit.
OPTIMISED = {"xla_backend_optimization_level": 3}
DEVICES_FLAG = "--xla_force_host_platform_device_count"

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {OPT_FLAG}".strip()

if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _cache = tempfile.mkdtemp(prefix="mjx-safe-sac-test-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache


def with_devices(devices: int) -> dict[str, str]:
    """os.environ for a subprocess with ``devices`` XLA host devices and this process's other XLA flags."""
    kept = " ".join(f for f in os.environ["XLA_FLAGS"].split() if not f.startswith(DEVICES_FLAG))
    return {**os.environ, "XLA_FLAGS": f"{kept} {DEVICES_FLAG}={devices}".strip()}
