"""Headless video of one robot of an online run, from the shell.

    MUJOCO_GL=osmesa python -m mjx_biped.video runs/online-20261213-120000 --robot 0

No JAX is imported.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

from mjx_biped.viz.video import HOLD_SECONDS, MAX_SECONDS, VideoError, render

# isort: split
import mujoco  # noqa: E402  (after viz.video chose the GL back-end)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mjx_biped.video",
        description="Render one robot of an online run (its trajectory.npz) to an .mp4 or .gif, headless: "
                    "MuJoCo's renderer with OSMesa (MUJOCO_GL=osmesa, the default here; Debian's libosmesa6) "
                    "or EGL (MUJOCO_GL=egl). The camera stands in front of the robot and follows it; the video "
                    "stops at the robot's verdict (completed, fell, diverged, stalled) and holds it 1 s. 'make video' installs what this needs.",
        epilog="Bad input prints one line and exits with code 2.")
    p.add_argument("run_dir", type=pathlib.Path, metavar="RUN_DIR", help="online run directory with trajectory.npz")
    p.add_argument("--robot", type=int, default=0, help="robot index, as in summary.csv (default 0)")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="output file, .mp4 (needs the [video] extra) or .gif (default RUN_DIR/robot<N>.mp4)")
    p.add_argument("--fps", type=int, default=25, help="frames per second (default 25)")
    p.add_argument("--width", type=int, default=480, help="pixels (default 480)")
    p.add_argument("--height", type=int, default=360, help="pixels (default 360)")
    p.add_argument("--every", type=int, default=None,
                   help="draw every N-th trajectory sample (default: the fewest that keep the video within "
                        f"{MAX_SECONDS:g} s)")
    p.add_argument("--no-caption", action="store_true", help="no caption")
    return p


def main(argv: list[str] | None = None) -> int:
    ns = parser().parse_args(argv)
    prog = "python -m mjx_biped.video"
    try:
        v = render(ns.run_dir, ns.robot, ns.out, fps=ns.fps, width=ns.width, height=ns.height, every=ns.every,
                   caption=not ns.no_caption)
    except VideoError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except (ImportError, RuntimeError, mujoco.FatalError) as err:
        gl = os.environ.get("MUJOCO_GL", "")
        print(f"{prog}: error: cannot render with MUJOCO_GL={gl!r}: {str(err).splitlines()[0]} "
              f"(for osmesa: apt-get install libosmesa6, or run 'make video')", file=sys.stderr)
        return 1
    ms = 1000 * v.render_seconds / max(v.rendered, 1)
    held = f"; the verdict held {HOLD_SECONDS:g} s" if v.frames > v.rendered else ""
    print(f"{v.path}: {v.frames} frames ({v.rendered} rendered, every {v.every} samples{held}), {v.width}x{v.height} at {v.fps} fps: {v.frames / v.fps:.1f} s of video for "
          f"{v.sim_seconds:.2f} s simulated; {ms:.0f} ms per rendered frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
