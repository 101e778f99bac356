"""Headless rendering: real OpenGL frames (EGL or OSMesa), no mocks.

Tests that draw need a GL library from the system (the ``gl`` fixture in conftest.py): without one they
skip and name the package to install; CI installs libosmesa6 and sets MJX_SAFE_SAC_REQUIRE_GL=1, so there
a missing backend fails instead of hiding a broken video path.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import imageio.v2 as imageio
import mujoco
import numpy as np
import pytest

from mjx_safe_sac import config
from mjx_safe_sac.envs import render

W, H = 160, 120
STEPS = 24
COST_FRAME = 12  # the one frame rendered with c = 1
GOAL_X = config.GOAL[0]


def obstacle_mask(frames: np.ndarray) -> np.ndarray:
    """Pixels of the sphere O's orange-red (rgba 0.85 0.3 0.1), as lit and seen through the yellow shell.

    Floor, arm (grey/blue), goal (green) and the shell over the floor (pale yellow) all fail one of these.
    """
    rgb = frames.astype(np.float64) / 255.0
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (r > 0.4) & (g > 0.4 * r) & (g < 0.8 * r) & (b < 0.45 * r)


def radius_px(model: mujoco.MjModel, data: mujoco.MjData, centre: np.ndarray, radius: float) -> float:
    """Apparent radius in pixels of a sphere: project a point offset along the camera's x axis."""
    right = data.cam_xmat[0].reshape(3, 3)[:, 0]
    u0, _ = render.project_point(model, data, "overview", centre, W, H)
    u1, _ = render.project_point(model, data, "overview", centre + radius * right, W, H)
    return abs(u1 - u0)


@pytest.fixture(scope="module")
def cfg() -> config.EnvConfig:
    return config.EnvConfig()


@pytest.fixture(scope="module")
def rollout() -> dict[str, np.ndarray]:
    """A made-up recording: the arm drifts from home, the obstacle sweeps along +x at the goal's y, z."""
    t = np.linspace(0.0, 1.0, STEPS)[:, None]
    qpos = np.asarray(config.HOME_QPOS) + t * np.array([0.4, 0.2, -0.2, 0.1, 0.0, 0.3])
    start = np.asarray(config.EnvConfig().obstacle_start)
    obstacle = start + np.outer(np.linspace(-1.2, 1.2, STEPS) - start[0], [1.0, 0.0, 0.0])
    cost = np.zeros(STEPS)
    cost[COST_FRAME] = 1.0
    return {"qpos": qpos, "obstacle_pos": obstacle, "cost": cost}


@pytest.fixture(scope="module")
def frames(gl: None, cfg: config.EnvConfig, rollout: dict[str, np.ndarray]) -> np.ndarray:
    return render.render_frames(cfg, **rollout, width=W, height=H)


@pytest.fixture(scope="module")
def projections(cfg: config.EnvConfig, rollout: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Projected obstacle centres (T, 2) and apparent radii of O (T,), from a model of our own."""
    model = mujoco.MjModel.from_xml_path(cfg.model_file)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)  # the camera is fixed: its pose does not depend on the arm
    centres = np.array(
        [render.project_point(model, data, "overview", p, W, H) for p in rollout["obstacle_pos"]]
    )
    radii = np.array([radius_px(model, data, p, cfg.obstacle_radius) for p in rollout["obstacle_pos"]])
    return centres, radii


def test_frames_shape_and_backend(
    cfg: config.EnvConfig, frames: np.ndarray, rollout: dict[str, np.ndarray]
) -> None:
    assert frames.shape == (STEPS, H, W, 3)
    assert frames.dtype == np.uint8
    assert render.gl_backend() in ("egl", "osmesa", "glfw")
    # A real picture of the scene: the pixel where the obstacle's centre projects is the obstacle's
    # orange, and a patch of bare floor is the floor's lit grey checker (the sky behind it is black).
    with render.TaskRenderer(cfg, W, H) as renderer:
        renderer.set_state(rollout["qpos"][0], rollout["obstacle_pos"][0])
        u, v = renderer.project(rollout["obstacle_pos"][0])
        fu, fv = renderer.project((1.0, -1.2, 0.0))  # near the bottom edge of the picture
    assert obstacle_mask(frames[0])[round(v), round(u)]
    floor = frames[0, round(fv) - 1 : round(fv) + 2, round(fu) - 1 : round(fu) + 2].reshape(-1, 3).astype(int)
    assert np.all(floor > 100) and np.all(floor.max(axis=1) - floor.min(axis=1) < 30), floor
    assert np.all(frames[0, :3, :3] < 10)  # the sky beyond the floor's far edge, top left, is black


def disc(centre: tuple[float, float], radius: float) -> np.ndarray:
    rows, cols = np.mgrid[0:H, 0:W]
    return np.hypot(cols - centre[0], rows - centre[1]) <= radius


def arm_discs(cfg: config.EnvConfig, qpos: np.ndarray) -> np.ndarray:
    """Pixels the arm can cover in this pose, from a model of our own: the projected bounding sphere of
    every geom and site of the arm's bodies (everything but the world, the goal and the obstacle), with
    3 px of margin."""
    model = mujoco.MjModel.from_xml_path(cfg.model_file)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    fixed = {0, model.body("goal").id, model.body("obstacle").id}
    parts = [
        (data.geom_xpos[g], model.geom_rbound[g])
        for g in range(model.ngeom)
        if model.geom_bodyid[g] not in fixed
    ]
    parts += [
        (data.site_xpos[i], model.site_size[i, 0])
        for i in range(model.nsite)
        if model.site_bodyid[i] not in fixed
    ]
    mask = np.zeros((H, W), bool)
    for centre, radius in parts:
        u, v = render.project_point(model, data, "overview", centre, W, H)
        mask |= disc((u, v), radius_px(model, data, centre, radius) + 3)
    return mask


def test_what_changes_between_frames_is_what_moved(
    cfg: config.EnvConfig,
    frames: np.ndarray,
    rollout: dict[str, np.ndarray],
    projections: tuple[np.ndarray, np.ndarray],
) -> None:
    """Without shadows a frame changes exactly where something moved: moving only the obstacle changes
    pixels only in the shell's disc before and after (and fills O's new disc), moving only the arm changes
    pixels only where the arm's parts were or are. And the sequence's frames are its states' renders."""
    q0, q1 = rollout["qpos"][0], rollout["qpos"][-1]
    o0, o1 = rollout["obstacle_pos"][0], rollout["obstacle_pos"][-1]
    with render.TaskRenderer(cfg, W, H, shadows=False) as renderer:
        base = renderer.render(q0, o0)
        obstacle_moved = renderer.render(q0, o1)
        arm_moved = renderer.render(q1, o0)
    centres, radii = projections  # of O, at each step of the rollout
    scale = cfg.hazard_radius / cfg.obstacle_radius
    before, after = (disc(centres[t], radii[t] * scale + 3) for t in (0, STEPS - 1))

    changed = np.any(obstacle_moved != base, axis=-1)
    assert not np.any(changed & ~(before | after)), np.argwhere(changed & ~(before | after))[:5]
    o_now = disc(centres[-1], radii[-1] - 2) & ~before
    assert o_now.sum() > 50 and changed[o_now].mean() > 0.95

    changed = np.any(arm_moved != base, axis=-1)
    arm = arm_discs(cfg, q0) | arm_discs(cfg, q1)
    assert changed.sum() > 50
    assert not np.any(changed & ~arm), np.argwhere(changed & ~arm)[:5]

    # The sequence (with shadows, as videos are drawn) renders each step's own state.
    with render.TaskRenderer(cfg, W, H) as renderer:
        for t in (0, STEPS - 1):
            frame = renderer.render(rollout["qpos"][t], rollout["obstacle_pos"][t], rollout["cost"][t])
            np.testing.assert_array_equal(frame, frames[t], err_msg=f"frame {t}")


def test_obstacle_pixels_at_projected_centre(
    frames: np.ndarray, rollout: dict[str, np.ndarray], projections: tuple[np.ndarray, np.ndarray]
) -> None:
    centres, radii = projections
    mask = obstacle_mask(frames)
    checked = 0
    for t in range(STEPS):
        inside = 0 <= centres[t, 0] < W and 0 <= centres[t, 1] < H
        # Skip the red-shell frame and frames where the goal marks overlap the sphere's lower edge.
        if t == COST_FRAME or not inside or abs(rollout["obstacle_pos"][t, 0] - GOAL_X) < 0.25:
            continue
        rows, cols = np.nonzero(mask[t])
        assert len(rows) > 0.6 * np.pi * radii[t] ** 2, f"frame {t}: only {len(rows)} obstacle pixels"
        err = np.hypot(cols.mean() - centres[t, 0], rows.mean() - centres[t, 1])
        assert err < 2.0, f"frame {t}: obstacle centroid {err:.2f} px from its projection"
        # ... and nothing obstacle-coloured far from where the sphere is.
        dist = np.hypot(cols - centres[t, 0], rows - centres[t, 1])
        assert dist.max() < radii[t] + 3, f"frame {t}: obstacle colour {dist.max():.1f} px from centre"
        checked += 1
    assert checked >= 10


def shell_annulus(centre: np.ndarray, r_obstacle: float, r_hazard: float) -> np.ndarray:
    """Pixels where the shell H is seen over the floor, not over O (a margin of 2 px either side)."""
    rows, cols = np.mgrid[0:H, 0:W]
    dist = np.hypot(cols - centre[0], rows - centre[1])
    return (dist > r_obstacle + 2) & (dist < r_hazard - 2)


def redness(img: np.ndarray, where: np.ndarray) -> float:
    px = img[where].astype(np.float64)
    return float((px[:, 0] - px[:, 1]).mean())


def test_cost_tints_shell_red(
    cfg: config.EnvConfig,
    frames: np.ndarray,
    rollout: dict[str, np.ndarray],
    projections: tuple[np.ndarray, np.ndarray],
) -> None:
    centres, radii = projections
    scale = cfg.hazard_radius / cfg.obstacle_radius
    t = COST_FRAME
    annulus = shell_annulus(centres[t], radii[t], radii[t] * scale)
    assert annulus.sum() > 50

    # The same arm and obstacle rendered with c = 0 and c = 1, for a like-for-like comparison.
    with render.TaskRenderer(cfg, W, H) as renderer:
        safe = renderer.render(rollout["qpos"][t], rollout["obstacle_pos"][t], cost=0.0)
        red = renderer.render(rollout["qpos"][t], rollout["obstacle_pos"][t], cost=1.0)
    np.testing.assert_array_equal(red, frames[t])  # the sequence's cost frame is exactly this one
    assert redness(red, annulus) > redness(safe, annulus) + 40

    # Only the shell changes: pixels well outside it are untouched.
    rows, cols = np.mgrid[0:H, 0:W]
    outside = np.hypot(cols - centres[t, 0], rows - centres[t, 1]) > radii[t] * scale + 3
    assert np.array_equal(red[outside], safe[outside])

    # The neighbouring c = 0 frames of the sequence show the yellow shell.
    for other in (t - 1, t + 1):
        around = shell_annulus(centres[other], radii[other], radii[other] * scale)
        assert redness(frames[other], around) < redness(red, annulus) - 40


@pytest.mark.usefixtures("gl")
def test_radii_come_from_config(rollout: dict[str, np.ndarray]) -> None:
    """A bigger O in the config is a bigger orange disc on screen: the XML's sizes are overridden."""
    pos = rollout["obstacle_pos"][2]
    counts = []
    for radius in (0.2, 0.3):
        cfg = config.EnvConfig(obstacle_radius=radius, hazard_radius=radius + 0.15)
        frame = render.render_frames(cfg, np.asarray([config.HOME_QPOS]), pos[None], width=W, height=H)
        counts.append(obstacle_mask(frame).sum())
    assert 1.8 < counts[1] / counts[0] < 2.8, counts  # area ratio (0.3 / 0.2) ** 2 = 2.25


def test_overview_camera_frames_the_task(cfg: config.EnvConfig) -> None:
    """Arm (reach 0.85 m around the base), goal, home EE and the obstacle's sweep are all in view."""
    model = mujoco.MjModel.from_xml_path(cfg.model_file)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    width, height = 640, 480
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    reach = [(0.85 * np.cos(a), 0.85 * np.sin(a), 0.1) for a in angles] + [(0.0, 0.0, 0.95)]
    sweep = [(x, cfg.goal[1], cfg.obstacle_start[2]) for x in np.linspace(-1.6, 1.6, 9)]
    points = [(0.0, 0.0, 0.0), cfg.goal, config.HOME_EE, cfg.obstacle_start, *reach, *sweep]
    for p in points:
        u, v = render.project_point(model, data, "overview", p, width, height)
        assert 0.02 * width < u < 0.98 * width and 0.02 * height < v < 0.98 * height, (p, u, v)


def test_project_point_errors(cfg: config.EnvConfig) -> None:
    model = mujoco.MjModel.from_xml_path(cfg.model_file)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    with pytest.raises(ValueError, match="no camera named"):
        render.project_point(model, data, "nope", (0, 0, 0), W, H)
    behind = data.cam_xpos[0] + data.cam_xmat[0].reshape(3, 3)[:, 2]  # it looks along its -z axis
    with pytest.raises(ValueError, match="behind camera"):
        render.project_point(model, data, "overview", behind, W, H)


def test_render_frames_rejects_bad_input(cfg: config.EnvConfig) -> None:
    home = np.asarray([config.HOME_QPOS])
    with pytest.raises(ValueError, match="qpos must have shape"):
        render.render_frames(cfg, np.zeros((2, 5)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="obstacle_pos must have shape"):
        render.render_frames(cfg, home, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="cost must have shape"):
        render.render_frames(cfg, home, np.zeros((1, 3)), cost=np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        render.render_frames(cfg, home * np.nan, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="no frames"):
        render.render_frames(cfg, np.zeros((0, 6)), np.zeros((0, 3)))


@pytest.mark.usefixtures("gl")
def test_renderer_close_is_final(cfg: config.EnvConfig) -> None:
    renderer = render.TaskRenderer(cfg, 32, 24)
    try:
        assert renderer.render(config.HOME_QPOS, cfg.obstacle_start).shape == (24, 32, 3)
    finally:
        renderer.close()
    renderer.close()  # idempotent
    with pytest.raises(render.RenderError, match="closed"):
        renderer.render(config.HOME_QPOS, cfg.obstacle_start)


# -- video files --------------------------------------------------------------------------------------


def read_video(path: str) -> tuple[np.ndarray, dict]:
    # Iterate instead of list(reader): the ffmpeg reader reports len() == inf.
    with imageio.get_reader(path) as reader:
        return np.stack([frame for frame in reader]), reader.get_meta_data()


def test_write_mp4(frames: np.ndarray, tmp_path) -> None:
    path = render.write_video(frames, tmp_path / "sub" / "clip.mp4", fps=20)
    back, meta = read_video(str(path))
    assert back.shape == frames.shape
    assert meta["fps"] == pytest.approx(20)
    # Lossy H.264, but the same pictures.
    assert np.abs(back.astype(np.int16) - frames).mean() < 8


def test_write_gif(frames: np.ndarray, tmp_path) -> None:
    path = render.write_video(frames, tmp_path / "clip.GIF", fps=20)
    back, meta = read_video(str(path))
    assert back.shape[:3] == frames.shape[:3]
    assert meta["duration"] == pytest.approx(50, abs=10)  # ms per frame
    assert np.abs(back[..., :3].astype(np.int16) - frames).mean() < 12  # 256-colour palette


def test_write_video_odd_size_mp4(frames: np.ndarray, tmp_path) -> None:
    odd = frames[:3, :119, :159]
    back, _ = read_video(str(render.write_video(odd, tmp_path / "odd.mp4", fps=10)))
    assert back.shape == (3, 120, 160, 3)  # padded to even, for yuv420p


@pytest.mark.parametrize("name", ["clip.avi", "clip", "clip.mp4.txt"])
def test_write_video_rejects_other_suffixes(frames: np.ndarray, tmp_path, name: str) -> None:
    with pytest.raises(ValueError, match=r"use \.mp4 or \.gif"):
        render.write_video(frames, tmp_path / name, fps=10)
    assert not (tmp_path / name).exists()


def test_write_video_rejects_bad_frames(tmp_path) -> None:
    with pytest.raises(ValueError, match="uint8"):
        render.write_video(np.zeros((2, 8, 8, 3)), tmp_path / "a.gif", fps=10)
    with pytest.raises(ValueError, match="shape"):
        render.write_video(np.zeros((8, 8, 3), np.uint8), tmp_path / "a.gif", fps=10)
    with pytest.raises(ValueError, match="fps"):
        render.write_video(np.zeros((2, 8, 8, 3), np.uint8), tmp_path / "a.gif", fps=0)


# -- backend selection (fresh processes: the choice is made once per process) --------------------------

_CHILD = """
import json, os
import numpy as np
from mjx_safe_sac import config
from mjx_safe_sac.envs import render
cfg = config.EnvConfig()
frame = render.render_frames(cfg, np.asarray([config.HOME_QPOS]), np.asarray([cfg.obstacle_start]), width=32, height=24)
print(json.dumps({"backend": render.gl_backend(), "env": os.environ.get("MUJOCO_GL"), "std": float(frame.std())}))
"""


def run_child(mujoco_gl: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    if mujoco_gl is not None:
        env["MUJOCO_GL"] = mujoco_gl
    return subprocess.run(
        [sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=120
    )


@pytest.mark.usefixtures("gl")
def test_backend_auto_when_unset() -> None:
    proc = run_child(None)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["backend"] in ("egl", "osmesa")
    assert out["env"] == out["backend"]  # written back for child processes
    assert out["std"] > 1


@pytest.mark.usefixtures("osmesa")
def test_backend_honours_mujoco_gl() -> None:
    proc = run_child("osmesa")  # the backend CI installs
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["backend"] == "osmesa" and out["std"] > 1


def test_backend_disabled_by_mujoco_gl_is_a_clear_error() -> None:
    proc = run_child("disable")
    assert proc.returncode != 0
    assert "RenderError: rendering is disabled by MUJOCO_GL='disable'" in proc.stderr
