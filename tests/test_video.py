"""The headless video of an online run (mjx_biped.viz.video), on a synthetic 3-sample trajectory.

Rendering runs in a subprocess: MuJoCo chooses its GL back-end (MUJOCO_GL) when
first imported, and this process imported it already.  The rendering tests skip
where OSMesa (Debian's libosmesa6, installed by ``make video``) or the
``[video]`` extra is missing; the bad-input tests always run.
"""

import ctypes.util
import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

from mjx_biped.cli import video as video_cli
from mjx_biped.robot import model
from mjx_biped.runs import formats
from mjx_biped.viz import video

HAS_OSMESA = ctypes.util.find_library("OSMesa") is not None
HAS_VIDEO_EXTRA = all(importlib.util.find_spec(m) is not None for m in ("imageio", "imageio_ffmpeg", "PIL"))
needs_osmesa = pytest.mark.skipif(not HAS_OSMESA, reason="OSMesa (libOSMesa.so) not installed; `make video` installs libosmesa6")
needs_extra = pytest.mark.skipif(not HAS_VIDEO_EXTRA, reason="the [video] extra (imageio, imageio-ffmpeg) is not installed")

W, H = 160, 120
# subprocess forks and execs at once (no Python runs in the child), so JAX's warning about fork does not apply.
fork_ok = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")


def write_run(run_dir, n=3, groups=("clean", "mass 4.189 kg")):
    """A trajectory.npz as online.finish writes it: [T, R, ...] samples, the right hip roll opening."""
    m = model.load()
    r = len(groups)
    joints = np.zeros((n, r, len(model.JOINT_NAMES)), np.float32)
    joints[:, :, model.JOINT_NAMES.index("right_hip_roll")] = np.linspace(0.0, np.pi / 2, n)[:, None]
    np.savez_compressed(
        run_dir / "trajectory.npz", format=formats.tag("trajectory"),
        group=np.array(groups), dt=0.004,
        cycle=np.repeat(np.arange(n, dtype=np.int32)[:, None] * 25, r, axis=1),
        root=np.broadcast_to(m.qpos0[:7], (n, r, 7)).astype(np.float32),
        joints=joints,
        com=np.zeros((n, r, 2), np.float32),
        status=np.zeros((n, r), np.int32),
        target_index=np.repeat(np.arange(n, dtype=np.int32)[:, None], r, axis=1))
    return run_dir


def render_cli(*args):
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    return subprocess.run([sys.executable, "-m", "mjx_biped.video", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=120)


@pytest.mark.timeout(150)
@fork_ok
@needs_osmesa
@needs_extra
def test_mp4_has_one_frame_per_sample_of_the_right_size(tmp_path):
    write_run(tmp_path)
    out = tmp_path / "robot1.mp4"
    p = render_cli(tmp_path, "--robot", 1, "--out", out, "--width", W, "--height", H)
    assert p.returncode == 0, p.stderr
    assert "3 frames" in p.stdout
    import imageio.v2 as imageio

    with imageio.get_reader(out) as reader:
        frames = [np.asarray(f) for f in reader]
    assert len(frames) == 3
    assert all(f.shape == (H, W, 3) for f in frames)
    assert frames[0].std() > 5  # not a blank image
    assert np.abs(frames[2].astype(int) - frames[0].astype(int)).mean() > 0.5  # the leg moved


@pytest.mark.timeout(150)
@fork_ok
@needs_osmesa
def test_gif_needs_only_pillow(tmp_path):
    write_run(tmp_path)
    out = tmp_path / "robot0.gif"
    p = render_cli(tmp_path, "--out", out, "--width", W, "--height", H, "--no-caption")
    assert p.returncode == 0, p.stderr
    from PIL import Image

    with Image.open(out) as img:
        assert img.n_frames == 3
        assert img.size == (W, H)


def test_frame_samples_cap_the_length_and_stop_at_the_verdict():
    running = np.zeros(2000, np.int32)
    idx = video.frame_samples(running, fps=25, every=None)
    assert len(idx) <= 25 * (video.MAX_SECONDS - video.HOLD_SECONDS) + 1 and idx[-1] == 1999 and idx[1] == 5
    fell = running.copy()
    fell[100:] = 2  # falls at sample 100; frozen after
    assert np.array_equal(video.frame_samples(fell, fps=25, every=1), np.arange(101))
    assert np.array_equal(video.frame_samples(fell, fps=25, every=30), [0, 30, 60, 90, 100])


def error_of(capsys, *argv):
    code = video_cli.main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    return code, err


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    code, err = error_of(capsys, tmp_path / "missing")
    assert code == 2 and "no run directory" in err
    code, err = error_of(capsys, tmp_path)
    assert code == 2 and "trajectory.npz does not exist" in err
    write_run(tmp_path)
    for robot in (2, -1):
        code, err = error_of(capsys, tmp_path, "--robot", robot)
        assert code == 2 and "robots 0..1" in err
    code, err = error_of(capsys, tmp_path, "--out", tmp_path / "x.avi")
    assert code == 2 and ".mp4 or .gif" in err
    assert not list(tmp_path.glob("robot*")) and not (tmp_path / "x.avi").exists()
