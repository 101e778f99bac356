"""Shared test helpers.

- ``tmpfs``: a small or read-only tmpfs mount for write-failure tests (skips with the reason where none
  can be mounted).
- ``gl`` / ``osmesa``: which system libraries the rendering tests need, and what to do without them.
  Rendering needs an OpenGL library the operating system provides (EGL from a GPU driver or Mesa, or
  OSMesa). Without one, the tests that draw frames skip with the package to install, so the README's test
  command passes on a bare machine. CI installs libosmesa6 and sets ``MJX_SAFE_SAC_REQUIRE_GL=1``, which
  turns those skips into failures: there a missing backend is a broken video path, not a bare machine.
- What XLA sees (tests/xla_env.py, imported before JAX starts): backend optimisation off (the same
  programs, compiled faster) and one compilation cache for the session; ``xla_env.with_devices(n)`` is the
  environment of a subprocess with n XLA host devices.
"""

from __future__ import annotations

import ctypes.util
import functools
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import xla_env  # noqa: F401  (before JAX starts: XLA_FLAGS and the compilation cache)

from mjx_safe_sac import config
from mjx_safe_sac.envs import render

INSTALL_HINT = "apt-get install libosmesa6 (or a GPU driver / libegl1 with Mesa for EGL)"


def _skip_or_fail(reason: str) -> None:
    if os.environ.get("MJX_SAFE_SAC_REQUIRE_GL") == "1":
        pytest.fail(f"{reason} (MJX_SAFE_SAC_REQUIRE_GL=1: rendering must work here)")
    pytest.skip(reason)


@functools.cache
def gl_failure() -> str | None:
    """Why this process cannot render a frame, or None if it can (tried once, with a real frame)."""
    cfg = config.EnvConfig()
    try:
        render.render_frames(
            cfg, np.asarray([config.HOME_QPOS]), np.asarray([cfg.obstacle_start]), width=8, height=8
        )
    except render.RenderError as exc:
        return str(exc)
    return None


def require_gl() -> None:
    """Skip (or, under MJX_SAFE_SAC_REQUIRE_GL=1, fail) the calling test when no GL backend works."""
    why = gl_failure()
    if why is not None:
        _skip_or_fail(f"no OpenGL backend for headless rendering: {INSTALL_HINT} ({why})")


def require_osmesa() -> None:
    """Skip (or fail, as above) when the OSMesa library itself is not installed."""
    if ctypes.util.find_library("OSMesa") is None:
        _skip_or_fail("libOSMesa not found: apt-get install libosmesa6")


@pytest.fixture(scope="session")
def gl() -> None:
    """Depend on this fixture to need a working GL backend."""
    require_gl()


@pytest.fixture(scope="session")
def osmesa() -> None:
    """Depend on this fixture to need the OSMesa library."""
    require_osmesa()


@pytest.fixture
def tmpfs() -> Iterator[Callable[..., Path]]:
    """``mount(path, size, readonly=False)``: a fresh tmpfs at ``path``, unmounted after the test.

    Root runs these tests, so chmod would not stop a write; a small or read-only mount does. Where no
    tmpfs can be mounted the test is skipped with the reason, which pytest's summary shows."""
    mounted: list[Path] = []

    def mount(path: Path, size: str, readonly: bool = False) -> Path:
        path.mkdir(parents=True, exist_ok=True)
        if shutil.which("mount") is None:
            pytest.skip("needs a tmpfs mount: no `mount` command on this machine")
        options = f"size={size}" + (",ro" if readonly else "")
        result = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True
        )
        if result.returncode:
            why = " ".join(result.stderr.split()) or f"exit code {result.returncode}"
            pytest.skip(f"needs a tmpfs mount, and `mount -t tmpfs` failed here: {why}")
        mounted.append(path)
        return path

    yield mount
    for path in reversed(mounted):
        subprocess.run(["umount", "-l", str(path)], check=False)
