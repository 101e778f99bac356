"""Regenerate ``docs/render_example.png``, the frame the README shows.

The arm at its home pose (``config.HOME_QPOS``), the obstacle at its start (0.2 m above the goal), from the
scene's "overview" camera at 640x480, rendered headless exactly as evaluation videos are.

    python docs/make_render_example.py [OUTPUT.png]
"""

from __future__ import annotations

import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from mjx_safe_sac import config
from mjx_safe_sac.envs import render

OUTPUT = Path(__file__).resolve().parent / "render_example.png"


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else OUTPUT
    cfg = config.EnvConfig()
    frames = render.render_frames(
        cfg,
        qpos=np.asarray([config.HOME_QPOS]),
        obstacle_pos=np.asarray([cfg.obstacle_start]),
        cost=np.zeros(1),
        width=640,
        height=480,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out, frames[0])
    print(f"wrote {out} ({render.gl_backend()} backend)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
