"""Headless rendering of recorded rollouts with MuJoCo's C renderer, and video writing.

Frames come from *replaying* what a rollout recorded (joint angles, obstacle centres, costs) in MuJoCo C,
one ``mj_kinematics`` per frame, so rendering never touches the compiled MJX rollout.

GL backend, and why it is chosen here rather than left to ``import mujoco``:
  * ``import mujoco`` picks its own ``mujoco.GLContext`` from ``MUJOCO_GL`` *at import time* (GLFW when
    unset, which needs a display). The eval CLI and the environment import mujoco long before anything
    renders, so setting ``MUJOCO_GL`` from this module would come too late for ``mujoco.Renderer``.
    This module therefore does not use ``mujoco.Renderer``: it builds the offscreen context itself from
    the backend's own ``GLContext`` class (``mujoco.egl`` / ``mujoco.osmesa`` / ``mujoco.glfw``).
  * What does fix the backend for the whole process is PyOpenGL: its platform (``PYOPENGL_PLATFORM``) is
    read once, when ``OpenGL`` is first imported. The choice is made lazily, at the first render, and
    before this module imports any backend (so before PyOpenGL, unless someone else imported it earlier,
    in which case its platform wins).
  * Order: ``MUJOCO_GL`` if the user set it (egl, osmesa or glfw/glx; no fallback: they asked for it);
    else the platform PyOpenGL already has or ``PYOPENGL_PLATFORM`` names; else EGL if a throwaway
    subprocess can create an EGL context and a MuJoCo render context (probed out of process because a
    failed EGL attempt would pin PyOpenGL to EGL and make the OSMesa fallback impossible); else OSMesa.
    The result is written back to ``MUJOCO_GL`` so child processes agree.

Pixel convention (``project_point`` and the frames): ``frame[row, col]``, row 0 at the top; a projected
point ``(u, v)`` is in the same index units, so the pixel whose centre it falls on is
``frame[round(v), round(u)]``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjx_safe_sac.config import EnvConfig

OBSTACLE_GEOM = "obstacle_geom"
HAZARD_GEOM = "hazard_geom"
GOAL_GEOM = "goal_geom"
OBSTACLE_BODY = "obstacle"
GOAL_BODY = "goal"
DEFAULT_CAMERA = "overview"

# Shell colours: the scene's translucent yellow when c = 0, translucent red on steps with c = 1.
HAZARD_RGBA_SAFE = (1.0, 0.85, 0.2, 0.25)
HAZARD_RGBA_COST = (1.0, 0.05, 0.05, 0.3)
# The goal-tolerance ball drawn around the goal marker (a decoration, not a model geom).
GOAL_ZONE_RGBA = (0.1, 0.8, 0.2, 0.3)

VIDEO_SUFFIXES = (".mp4", ".gif")
SHADOW_SIZE = 1024

_DISABLED = ("disable", "disabled", "off", "false", "0")
_GLFW_ALIASES = ("glfw", "glx", "enable", "enabled", "on", "true", "1")

_backend: str | None = None
_egl_failure = ""  # why the EGL probe failed, for the error message if the fallback fails too


class RenderError(RuntimeError):
    """No usable OpenGL backend, or the chosen one failed to create a context."""


# -- GL backend ---------------------------------------------------------------------------------------

_PROBE = """
import mujoco
from mujoco.{backend} import GLContext
ctx = GLContext(16, 16)
ctx.make_current()
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value).free()
ctx.free()
"""


def _probe(backend: str) -> tuple[bool, str]:
    """Can ``backend`` create a GL context and a MuJoCo render context? Tried in a child process."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE.format(backend=backend)],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return False, str(err)
    tail = (proc.stderr or proc.stdout).strip().splitlines()
    return proc.returncode == 0, tail[-1] if tail else f"exit code {proc.returncode}"


def _pyopengl_platform() -> str | None:
    """The platform PyOpenGL is already committed to in this process, if it has been imported."""
    platform_mod = sys.modules.get("OpenGL.platform")
    if platform_mod is None:
        return None
    name = type(getattr(platform_mod, "PLATFORM", None)).__name__.lower()
    for backend in ("egl", "osmesa"):
        if backend in name:
            return backend
    return "glfw"  # GLX or another windowing platform: only a display-backed context can work


def _normalise(value: str, source: str) -> str:
    value = value.strip().lower()
    if value in _DISABLED:
        raise RenderError(f"rendering is disabled by {source}={value!r}")
    if value in ("egl", "osmesa"):
        return value
    if value in _GLFW_ALIASES:
        return "glfw"
    raise RenderError(f"{source}={value!r} is not a GL backend: use egl, osmesa or glfw")


def gl_backend() -> str:
    """The OpenGL backend this process renders with ('egl', 'osmesa' or 'glfw'), chosen once.

    See the module docstring for the order. Call it early (before anything imports PyOpenGL) to pin the
    choice; rendering calls it anyway.
    """
    global _backend, _egl_failure
    if _backend is not None:
        return _backend
    requested = os.environ.get("MUJOCO_GL", "").strip()
    if requested:
        backend = _normalise(requested, "MUJOCO_GL")
    elif (already := _pyopengl_platform()) is not None:
        backend = already
    elif os.environ.get("PYOPENGL_PLATFORM", "").strip():
        backend = _normalise(os.environ["PYOPENGL_PLATFORM"], "PYOPENGL_PLATFORM")
    else:
        ok, why = _probe("egl")
        backend = "egl" if ok else "osmesa"
        if not ok:
            _egl_failure = why
        os.environ["MUJOCO_GL"] = backend  # so child processes (and a later `import mujoco`) agree
    _backend = backend
    return backend


def _gl_context(width: int, height: int) -> Any:
    backend = gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        ctx = GLContext(width, height)
        ctx.make_current()
    except Exception as err:  # ImportError, RuntimeError, GLError, ...: one clear message for all
        hint = "install libosmesa6 (OSMesa) or a GPU driver with EGL, or set MUJOCO_GL"
        egl = f"; EGL probe: {_egl_failure}" if _egl_failure else ""
        raise RenderError(f"cannot create a {backend!r} OpenGL context ({err}){egl}; {hint}") from err
    return ctx


# -- the task scene -----------------------------------------------------------------------------------


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    idx = mujoco.mj_name2id(model, kind, name)
    if idx < 0:
        raise ValueError(f"model has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
    return idx


def camera_id(model: mujoco.MjModel, camera: str | int) -> int:
    """Index of a named (or numbered) fixed camera, with a clear error for an unknown one."""
    if isinstance(camera, str):
        return _id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if not 0 <= camera < model.ncam:
        raise ValueError(f"camera index {camera} out of range: the model has {model.ncam} cameras")
    return int(camera)


def project_point(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str | int,
    point: Sequence[float] | np.ndarray,
    width: int,
    height: int,
) -> tuple[float, float]:
    """Pixel coordinates ``(u, v)`` = (column, row, row 0 at the top) of a world point in ``camera``.

    ``data`` must have camera poses computed (``mj_kinematics`` then ``mj_camlight``; ``TaskRenderer``
    does both). Pinhole model with the camera's vertical field of view, as MuJoCo's renderer draws it.
    """
    cam = camera_id(model, camera)
    if model.cam_projection[cam] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE or np.any(
        model.cam_sensorsize[cam] > 0
    ):
        raise ValueError("project_point handles perspective cameras defined by fovy only")
    rot = data.cam_xmat[cam].reshape(3, 3)  # columns: camera x (right), y (up), z (backwards)
    local = rot.T @ (np.asarray(point, dtype=np.float64) - data.cam_xpos[cam])
    depth = -local[2]
    if depth <= 0:
        raise ValueError(f"point {tuple(point)} is behind camera {camera!r}")
    focal = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    # -0.5: pixel index i covers [i, i+1) of the image plane, so its centre sits at i + 0.5.
    u = 0.5 * width + focal * local[0] / depth - 0.5
    v = 0.5 * height - focal * local[1] / depth - 0.5
    return float(u), float(v)


def _as_frames(name: str, values: Any, cols: int | None, length: int | None) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    shape = (length if length is not None else "T",) + ((cols,) if cols else ())
    if (
        arr.ndim != len(shape)
        or (cols and arr.shape[-1] != cols)
        or (length is not None and len(arr) != length)
    ):
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


class TaskRenderer:
    """An offscreen renderer for the task scene; use as a context manager (it owns a GL context).

    The model is loaded privately from ``cfg.model_file`` and edited to match ``cfg``: the radii of O and
    H, and the goal position, so what is drawn is what the environment scored, not the XML's defaults.
    """

    def __init__(
        self,
        cfg: EnvConfig,
        width: int = 320,
        height: int = 240,
        camera: str | int = DEFAULT_CAMERA,
        shadows: bool = True,
    ) -> None:
        if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
            raise ValueError(f"width and height must be positive integers, got {width}x{height}")
        self._gl: Any = None  # set first, so close() (and __del__) work whatever __init__ reached
        self._ctx: mujoco.MjrContext | None = None
        self.cfg = cfg
        self.width, self.height = width, height
        model = mujoco.MjModel.from_xml_path(cfg.model_file)
        self.model = model
        self.camera = camera_id(model, camera)
        self._obstacle_geom = _id(model, mujoco.mjtObj.mjOBJ_GEOM, OBSTACLE_GEOM)
        self._hazard_geom = _id(model, mujoco.mjtObj.mjOBJ_GEOM, HAZARD_GEOM)
        self._obstacle_mocap = int(model.body_mocapid[_id(model, mujoco.mjtObj.mjOBJ_BODY, OBSTACLE_BODY)])
        self._goal_mocap = int(model.body_mocapid[_id(model, mujoco.mjtObj.mjOBJ_BODY, GOAL_BODY)])
        for geom, radius in (
            (self._obstacle_geom, cfg.obstacle_radius),
            (self._hazard_geom, cfg.hazard_radius),
        ):
            model.geom_size[geom, 0] = radius
            model.geom_rbound[geom] = radius
        # The offscreen buffer must hold the requested image: grow it rather than refuse a size.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        # Software GL spends most of a frame on the default 4096^2 shadow map; 1024 looks the same at
        # these sizes and renders about twice as fast.
        model.vis.quality.shadowsize = min(model.vis.quality.shadowsize, SHADOW_SIZE)

        self.data = mujoco.MjData(model)
        self.data.mocap_pos[self._goal_mocap] = cfg.goal
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = self.camera
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom + 16))
        # Floor reflections cost a second scene pass and only add mirrored arms; shadows show where the
        # sphere is above the floor, so they stay unless asked off (about 2x faster without).
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._pixels = np.empty((height, width, 3), dtype=np.uint8)

        self._gl = _gl_context(width, height)
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        except Exception:
            self.close()
            raise

    def __enter__(self) -> TaskRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # A safety net only: close explicitly (or use ``with``); at interpreter exit GL may be gone.
        try:
            self.close()
        except Exception:
            pass

    def close(self) -> None:
        """Free the MuJoCo render context, then the GL context (the former needs the latter current)."""
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def set_state(
        self, qpos: Sequence[float] | np.ndarray, obstacle_pos: Sequence[float] | np.ndarray
    ) -> None:
        """Pose the arm and the obstacle; computes bodies, geoms and cameras (``project_point`` needs them)."""
        self.data.qpos[:] = qpos
        self.data.mocap_pos[self._obstacle_mocap] = obstacle_pos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)  # mj_camlight reads subtree centres of mass
        mujoco.mj_camlight(self.model, self.data)

    def project(self, point: Sequence[float] | np.ndarray) -> tuple[float, float]:
        """``project_point`` for this renderer's camera and image size, at the current state."""
        return project_point(self.model, self.data, self.camera, point, self.width, self.height)

    def render(
        self,
        qpos: Sequence[float] | np.ndarray,
        obstacle_pos: Sequence[float] | np.ndarray,
        cost: float = 0.0,
    ) -> np.ndarray:
        """One (height, width, 3) uint8 frame; the shell is tinted red when ``cost`` is 1 (any cost > 0.5)."""
        if self._ctx is None:
            raise RenderError("renderer is closed")
        self.set_state(qpos, obstacle_pos)
        self.model.geom_rgba[self._hazard_geom] = HAZARD_RGBA_COST if cost > 0.5 else HAZARD_RGBA_SAFE
        mujoco.mjv_updateScene(
            self.model,
            self.data,
            self._option,
            self._perturb,
            self._cam,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        self._add_goal_marks()
        self._gl.make_current()  # another renderer may have been current
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._pixels, None, self._rect, self._ctx)
        return np.flipud(self._pixels).copy()  # OpenGL's row 0 is the bottom

    def _add_goal_marks(self) -> None:
        """Decorations drawn into the scene, not model geoms: a translucent ball of radius goal_tolerance
        around the goal (where 'goal reached' begins) and a pin from the floor up to it, which stays visible
        when the obstacle sits on the goal (it starts just above it)."""
        goal = np.asarray(self.cfg.goal, dtype=np.float64)
        rgba = np.asarray(GOAL_ZONE_RGBA, dtype=np.float32)
        for kind in ("zone", "pin"):
            scene = self._scene
            if scene.ngeom >= scene.maxgeom:
                return
            geom = scene.geoms[scene.ngeom]
            if kind == "zone":
                size = np.full(3, self.cfg.goal_tolerance)
                mujoco.mjv_initGeom(
                    geom, mujoco.mjtGeom.mjGEOM_SPHERE, size, goal, np.eye(3).reshape(-1), rgba
                )
            else:
                mujoco.mjv_initGeom(
                    geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).reshape(-1), rgba
                )
                mujoco.mjv_connector(
                    geom, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.006, np.array([goal[0], goal[1], 0.0]), goal
                )
            scene.ngeom += 1


def render_frames(
    cfg: EnvConfig,
    qpos: np.ndarray,
    obstacle_pos: np.ndarray,
    cost: np.ndarray | None = None,
    width: int = 320,
    height: int = 240,
    camera: str | int = DEFAULT_CAMERA,
    shadows: bool = True,
) -> np.ndarray:
    """Replay a recorded rollout: ``qpos`` (T, 6), ``obstacle_pos`` (T, 3), ``cost`` (T,) or None (all 0).

    Returns (T, height, width, 3) uint8 (all T frames are held in memory). Software GL (OSMesa, or EGL on
    Mesa) draws about 10-25 frames/s at 320x240 with shadows, 2-3x more with ``shadows=False``: for long
    episodes render every k-th step by slicing the inputs (``qpos[::k]``) and write at ``fps / k``.
    """
    qpos = _as_frames("qpos", qpos, cols=6, length=None)
    steps = len(qpos)
    if steps == 0:
        raise ValueError("qpos has no frames")
    obstacle_pos = _as_frames("obstacle_pos", obstacle_pos, cols=3, length=steps)
    cost = np.zeros(steps) if cost is None else _as_frames("cost", cost, cols=None, length=steps)
    frames = np.empty((steps, height, width, 3), dtype=np.uint8)
    with TaskRenderer(cfg, width=width, height=height, camera=camera, shadows=shadows) as renderer:
        for t in range(steps):
            frames[t] = renderer.render(qpos[t], obstacle_pos[t], float(cost[t]))
    return frames


# -- video files --------------------------------------------------------------------------------------


def write_video(
    frames: np.ndarray | Sequence[np.ndarray], path: str | os.PathLike[str], fps: float = 30.0
) -> Path:
    """Write (T, H, W, 3) uint8 frames to ``path``: .mp4 (H.264 via imageio-ffmpeg) or .gif (Pillow).

    mp4 needs even width and height (yuv420p); an odd one is padded by repeating the last row/column.
    A GIF stores delays in 1/100 s, so its fps is rounded to that, and Pillow merges identical
    consecutive frames into one longer frame.
    """
    import imageio.v2 as imageio  # deferred: only video writing needs it
    import imageio.v3 as iio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        what = f"suffix {suffix!r}" if suffix else "no suffix"
        raise ValueError(f"cannot write video {str(path)!r}: {what}; use .mp4 or .gif")
    if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3 or len(arr) == 0:
        raise ValueError(f"frames must have shape (T, H, W, 3) with T >= 1, got {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {arr.dtype}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mp4":
        pad = ((0, 0), (0, arr.shape[1] % 2), (0, arr.shape[2] % 2), (0, 0))
        arr = np.pad(arr, pad, mode="edge")
        # macro_block_size=1: keep the exact size instead of imageio's silent resize to multiples of 16.
        with imageio.get_writer(
            path, format="FFMPEG", fps=fps, codec="libx264", quality=8, macro_block_size=1
        ) as writer:
            for frame in arr:
                writer.append_data(frame)
    else:
        # Pillow's GIF writer takes the per-frame delay in milliseconds; loop=0 repeats forever.
        iio.imwrite(path, arr, extension=".gif", plugin="pillow", duration=1000.0 / fps, loop=0)
    return path
