"""Fixtures shared by several test modules."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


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
