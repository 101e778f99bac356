"""The split run (``--devices 2``, 64 envs, batch 256) of two checkouts, alternating in one run: a
before/after ratio for a change to the data-parallel program.

``python bench/compare_checkouts.py OLD_CHECKOUT NEW_CHECKOUT`` (e.g. ``git worktree add /tmp/old COMMIT``
first) runs bench/scaling.py's ``split`` child with each checkout's package, ``--repeats`` rounds with the
order alternating, and prints each side's updates/s, their medians and the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scaling  # noqa: E402  (its CHILD program, run with each checkout's package)


def main() -> None:
    parser = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path, help="checkout measured first in even rounds")
    parser.add_argument("new", type=Path, help="checkout to compare with it")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=20)
    args = parser.parse_args()
    for tree in (args.old, args.new):
        if not (tree / "mjx_safe_sac" / "__init__.py").is_file():
            parser.error(f"{tree}: not a checkout of this project (no mjx_safe_sac/)")
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    sides = [("old", args.old), ("new", args.new)]
    rates: dict[str, list[float]] = {"old": [], "new": []}
    for r in range(args.repeats):
        for name, tree in sides if r % 2 == 0 else sides[::-1]:
            proc = subprocess.run(
                [sys.executable, "-c", scaling.CHILD, "split", "1", str(args.iterations)],
                cwd=tree, env=env, capture_output=True, text=True,
            )  # fmt: skip
            if proc.returncode != 0:
                raise SystemExit(f"compare_checkouts.py: error: {tree}: {proc.stderr[-500:]}")
            rates[name].append(json.loads(proc.stdout.strip().splitlines()[-1])["updates_per_s"])
    for name, tree in sides:
        print(
            f"{name} {tree}: updates/s {[round(x, 1) for x in rates[name]]}, median {statistics.median(rates[name]):.1f}"
        )
    ratio = statistics.median(rates["new"]) / statistics.median(rates["old"])
    print(f"new / old: {ratio:.2f} (load average {os.getloadavg()})")


if __name__ == "__main__":
    main()
