"""A video of one robot of an online run, rendered headless from its ``trajectory.npz``.

    MUJOCO_GL=osmesa python -m mjx_biped.video runs/online-20261213-120000 --robot 0
    make video RUN=runs/online-20261213-120000          # installs what it needs first

Each trajectory sample (every ``record_every`` cycles) holds the free joint's
qpos (``root``) and the 16 moving joints (``joints``), i.e. the whole qpos: it
is placed into an ``MjData``, ``mj_forward`` poses the bodies and
``mujoco.Renderer`` draws one frame from a camera in front of the robot (on +X,
looking back along −X, so a frontal-plane leg raise opens to the image's left)
that follows the root in the ground plane.  A caption gives the robot's group,
simulated time, status and target index.  ``.mp4`` is written with
imageio-ffmpeg (the ``[video]`` extra), ``.gif`` with Pillow.

Rendering needs an OpenGL context without a display: this module sets
``MUJOCO_GL=osmesa`` (Debian's ``libosmesa6``) when MUJOCO_GL is unset, MuJoCo
has not been imported yet and libOSMesa is installed; ``MUJOCO_GL=egl`` works
too.  (With MUJOCO_GL=osmesa and no libOSMesa, ``import mujoco`` itself fails.)  The loaded
group's 0.1 m sphere is drawn on the right hand; the tilted group's floor is
drawn flat (the tilt is a rotation of gravity, DESIGN.md §2.5).  No JAX is
imported.
"""

from __future__ import annotations

import math
import os
import pathlib
import sys
import time
from typing import NamedTuple


def _default_gl() -> None:
    """``MUJOCO_GL=osmesa`` unless set, MuJoCo is already imported, or OSMesa is missing.

    MuJoCo picks its GL back-end when first imported, and with MUJOCO_GL=osmesa
    but no libOSMesa, ``import mujoco`` itself fails: so only where the library is.
    """
    if "mujoco" in sys.modules or "MUJOCO_GL" in os.environ:
        return
    import ctypes.util

    if ctypes.util.find_library("OSMesa"):
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


_default_gl()

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mjx_biped.robot import model  # noqa: E402
from mjx_biped.runs import formats  # noqa: E402
from mjx_biped.runs.fields import ConfigError  # noqa: E402
from mjx_biped.tasks.online.verdict import Verdict  # noqa: E402

MAX_SECONDS = 20.0  # default cap on the video's length when ``every`` is not given
HOLD_SECONDS = 1.0  # the last frame (the verdict) is held this long
KEYS = ("cycle", "root", "joints", "status", "group", "dt")
OPTIONAL_KEYS = ("target_index",)


class VideoError(ValueError):
    """Bad input: a missing run directory or trajectory, a bad robot index, a bad option."""


class Video(NamedTuple):
    path: pathlib.Path
    rendered: int  # frames drawn, one per drawn sample
    frames: int  # frames written: the rendered ones, then a verdict's frame held HOLD_SECONDS
    fps: int
    width: int
    height: int
    every: int  # trajectory samples per frame
    sim_seconds: float  # simulated time at the last frame
    render_seconds: float  # wall time spent in mj_forward + rendering (not encoding)


def load_trajectory(run_dir: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The arrays of ``<run_dir>/trajectory.npz`` that a video needs, checked for shape."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise VideoError(f"no run directory {run_dir}")
    path = run_dir / "trajectory.npz"
    if not path.is_file():
        raise VideoError(f"{path} does not exist (an online run writes it when it finishes)")
    try:
        with np.load(path) as f:
            try:
                formats.check_npz(f, "trajectory", path)
            except ConfigError as err:
                raise VideoError(str(err)) from None
            missing = [k for k in KEYS if k not in f]
            if missing:
                raise VideoError(f"{path} lacks {', '.join(missing)}")
            t = {k: f[k] for k in (*KEYS, *OPTIONAL_KEYS) if k in f}
    except formats.DAMAGED as err:  # truncated, empty, not an npz
        if isinstance(err, VideoError):
            raise
        raise VideoError(f"cannot read {path}: {err or type(err).__name__}") from None
    n_t, n_r = t["cycle"].shape[:2] if t["cycle"].ndim == 2 else (0, 0)
    if n_t == 0 or t["root"].shape != (n_t, n_r, 7) or t["joints"].shape != (n_t, n_r, len(model.JOINT_NAMES)) \
            or t["status"].shape != (n_t, n_r) or t["group"].shape != (n_r,):
        raise VideoError(f"{path} has no samples or unexpected shapes: cycle {t['cycle'].shape}, "
                         f"root {t['root'].shape}, joints {t['joints'].shape}, group {t['group'].shape}")
    return t


def frame_samples(status: np.ndarray, fps: int, every: int | None) -> np.ndarray:
    """Indices of the samples of one robot to draw.

    Samples run to the robot's verdict (its first non-running status: after
    it the robot is frozen and its ``cycle`` stops); ``every`` (default: the
    smallest stride that keeps the video, with the held last frame, within
    ``MAX_SECONDS`` at ``fps``) thins them, and the last one is always drawn.
    """
    done = np.flatnonzero(status != 0)
    end = int(done[0]) + 1 if done.size else len(status)
    if every is None:
        every = max(1, math.ceil(end / max(1.0, fps * (MAX_SECONDS - HOLD_SECONDS))))
    idx = np.arange(0, end, every)
    if idx[-1] != end - 1:
        idx = np.append(idx, end - 1)
    return idx


def _camera(distance: float) -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.azimuth, cam.elevation, cam.distance = 180.0, -8.0, distance  # on +X, looking along -X
    return cam


def _add_sphere(scene: mujoco.MjvScene, pos: np.ndarray, radius: float) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0, 0]),
                        pos, np.eye(3).ravel(), np.array([0.8, 0.25, 0.2, 1.0], np.float32))
    scene.ngeom += 1


def _captioner(width: int):
    """``caption(frame, text) -> frame`` drawing a dark strip with white text (Pillow)."""
    from PIL import Image, ImageDraw, ImageFont

    size = max(10, width // 34)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType
        font = ImageFont.load_default()

    def caption(frame: np.ndarray, text: str) -> np.ndarray:
        img = Image.fromarray(frame)
        draw = ImageDraw.Draw(img, "RGBA")
        draw.rectangle((0, 0, img.width, size + 10), fill=(0, 0, 0, 150))
        draw.text((6, 4), text, fill=(255, 255, 255, 255), font=font)
        return np.asarray(img)

    return caption


class _Writer:
    """Frames to ``.mp4`` (imageio-ffmpeg, H.264) or ``.gif`` (Pillow)."""

    def __init__(self, path: pathlib.Path, fps: int):
        self.path, self.fps, self.frames = path, fps, []
        self.mp4 = path.suffix.lower() == ".mp4"
        if self.mp4:
            try:
                import imageio.v2 as imageio
                import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary)
            except ImportError as err:
                raise VideoError(f"writing .mp4 needs the [video] extra ({err.name} is missing): "
                                 f"pip install -e '.[video]', or write a .gif") from None
            # H.264 wants even sizes; macro_block_size=2 keeps e.g. 480x360 as it is.
            self.writer = imageio.get_writer(path, fps=fps, codec="libx264", pixelformat="yuv420p",
                                             macro_block_size=2, quality=7, ffmpeg_log_level="error")

    def append(self, frame: np.ndarray) -> None:
        if self.mp4:
            self.writer.append_data(frame)
        else:
            from PIL import Image
            self.frames.append(Image.fromarray(frame).quantize(colors=255, method=Image.Quantize.MEDIANCUT))

    def close(self) -> None:
        if self.mp4:
            self.writer.close()
        elif self.frames:
            self.frames[0].save(self.path, save_all=True, append_images=self.frames[1:],
                                duration=round(1000 / self.fps), loop=0)


class _Stage:
    """The robot's model, camera and renderer: ``draw(root, joints) -> frame``, following the robot.

    A private model copy (its offscreen buffer is resized); ``loaded`` draws the
    added mass's sphere at its site.  A pose with a non-finite value (a diverged
    robot) draws the last finite one.
    """

    def __init__(self, width: int, height: int, loaded: bool):
        m = mujoco.MjModel.from_xml_path(str(model.MODEL_PATH))
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
        m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        self.m, self.d, self.b = m, mujoco.MjData(m), model.index(m)
        self.load_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, model.LOAD_SITE) if loaded else None
        self.cam = _camera(distance=3.2)
        self.qpos = m.qpos0.copy()
        self.renderer = mujoco.Renderer(m, height=height, width=width)

    def draw(self, root: np.ndarray, joints: np.ndarray) -> np.ndarray:
        q = self.qpos.copy()
        q[:7] = root
        q[self.b.qpos_adr] = joints
        if np.isfinite(q).all():
            self.qpos = q
        self.d.qpos[:] = self.qpos
        mujoco.mj_forward(self.m, self.d)
        self.cam.lookat[:] = (self.qpos[0], self.qpos[1], 0.75)
        self.renderer.update_scene(self.d, camera=self.cam)
        if self.load_site is not None:
            _add_sphere(self.renderer.scene, self.d.site_xpos[self.load_site], model.SPHERE_RADIUS)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


def _check_options(fps, width, height, every) -> None:
    for name, v in (("fps", fps), ("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or v < 2:
            raise VideoError(f"{name} must be an integer ≥ 2, got {v!r}")
    if every is not None and (not isinstance(every, (int, np.integer)) or every < 1):
        raise VideoError(f"every must be a positive integer, got {every!r}")


def _output(run_dir, robot, out, width: int, height: int, n_robots: int) -> pathlib.Path:
    """The checked output path of robot ``robot`` (default ``<run_dir>/robot<N>.mp4``)."""
    if not isinstance(robot, (int, np.integer)) or not 0 <= robot < n_robots:
        raise VideoError(f"robot {robot} out of range: the run has robots 0..{n_robots - 1}")
    out = pathlib.Path(out) if out is not None else pathlib.Path(run_dir) / f"robot{robot}.mp4"
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise VideoError(f"{out}: the output must end in .mp4 or .gif")
    if out.suffix.lower() == ".mp4" and (width % 2 or height % 2):
        raise VideoError(f"an .mp4 needs an even width and height, got {width}x{height}")
    if not out.parent.is_dir():
        raise VideoError(f"no directory {out.parent} for {out.name}")
    return out


def _caption_text(t: dict[str, np.ndarray], robot: int, group: str, i: int) -> str:
    """Group, simulated time, status and (if recorded) target index of sample ``i``."""
    status = int(t["status"][i, robot])
    st = Verdict(status).label if status in set(Verdict) else str(t["status"][i, robot])
    target = f"  target {int(t['target_index'][i, robot])}" if "target_index" in t else ""
    return f"robot {robot} ({group})  t = {t['cycle'][i, robot] * float(t['dt']):6.2f} s  {st}{target}"


def render(run_dir: str | pathlib.Path, robot: int = 0, out: str | pathlib.Path | None = None, fps: int = 25,
           width: int = 480, height: int = 360, every: int | None = None, caption: bool = True) -> Video:
    """Renders robot ``robot`` of the online run in ``run_dir`` to ``out`` (default ``<run_dir>/robot<N>.mp4``).

    Args:
      run_dir: an online run directory with ``trajectory.npz``.
      robot: index into the trajectory's robot axis (groups one after another, as in ``summary.csv``).
      out: ``.mp4`` (needs the ``[video]`` extra) or ``.gif``.
      fps: frames per second of the video; one frame per drawn sample.
      width, height: pixels (even, for H.264).
      every: draw every ``every``-th trajectory sample; default: as few as keep the video ≤ 20 s.
      caption: draw group, time, status and target index at the top.

    Returns:
      a ``Video`` with the path, frame count, and the wall time spent rendering.

    Raises:
      VideoError: bad input (nothing is written).
      RuntimeError / ImportError: no OpenGL context (e.g. OSMesa missing: ``apt-get install libosmesa6``).
    """
    _check_options(fps, width, height, every)
    t = load_trajectory(run_dir)
    out = _output(run_dir, robot, out, width, height, n_robots=t["cycle"].shape[1])
    dt = float(t["dt"])
    cycle, status = t["cycle"][:, robot], t["status"][:, robot]
    group = str(t["group"][robot])
    idx = frame_samples(status, fps, every)
    hold = round(HOLD_SECONDS * fps) if status[idx[-1]] != 0 else 0  # a verdict's frame is held
    every = int(idx[1] - idx[0]) if len(idx) > 1 else 1

    draw_caption = _captioner(width) if caption else None
    # online.OnlineConfig.groups() names the loaded group "mass <kg> kg"
    stage = _Stage(width, height, loaded=group.startswith("mass"))
    writer = None
    spent = 0.0
    try:
        writer = _Writer(out, fps)
        for i in idx:
            t0 = time.perf_counter()
            frame = stage.draw(t["root"][i, robot], t["joints"][i, robot])
            spent += time.perf_counter() - t0
            if draw_caption is not None:
                frame = draw_caption(frame, _caption_text(t, robot, group, i))
            writer.append(frame)
        for _ in range(hold):
            writer.append(frame)
    except BaseException:
        if writer is not None and writer.mp4:
            writer.writer.close()
        out.unlink(missing_ok=True)
        raise
    finally:
        stage.close()
    writer.close()
    return Video(path=out, rendered=len(idx), frames=len(idx) + hold, fps=fps, width=width, height=height, every=every,
                 sim_seconds=float(cycle[idx[-1]] * dt), render_seconds=spent)
