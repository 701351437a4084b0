"""The native step as an XLA FFI custom call (``native_step.cc``): built at first use, loaded, registered.

The C++ source is compiled once per machine and version (its hash, jax's and
mujoco's) into ``compilation.cache_dir()`` with ``$CXX`` (default ``g++``), against
``jax.ffi.include_dir()`` and the mujoco wheel's ``include/`` and
``libmujoco.so.*`` (the library the Python bindings already loaded, so the
``MjModel`` pointers are its own).  Where that fails, ``library()`` prints one
line and gives ``None``, and ``physics.make_native`` steps through
``jax.pure_callback`` instead.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import subprocess
import sys
import tempfile

import jax
import mujoco

from mjx_biped.engine.compilation import cache_dir
from mjx_biped.robot import native

SOURCE = pathlib.Path(__file__).with_name("native_step.cc")
TARGET = "mjx_biped_native_step"
# the model of one perturbation (tilt rad, added mass kg) as an mjModel*, or NULL
RESOLVER = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_float, ctypes.c_float)
_KEEP: list = []  # what the contexts point at: the steppers (their models) and resolvers, for the process


def _mujoco_library() -> pathlib.Path:
    libs = sorted(pathlib.Path(mujoco.__file__).parent.glob("libmujoco.so.*"))
    if not libs:
        raise OSError("no libmujoco.so.* in the mujoco package")
    return libs[0]


def _build(out: pathlib.Path) -> None:
    """Compile ``SOURCE`` into the shared library ``out`` (atomically: a concurrent build cannot half-write it)."""
    lib = _mujoco_library()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        part = pathlib.Path(tmp) / out.name
        subprocess.run([os.environ.get("CXX", "g++"), "-O2", "-std=c++17", "-shared", "-fPIC", "-ffp-contract=off",
                        "-isystem", jax.ffi.include_dir(), "-isystem", str(lib.parent / "include"), str(SOURCE),
                        "-o", str(part), f"-L{lib.parent}", f"-l:{lib.name}", f"-Wl,-rpath,{lib.parent}"],
                       check=True, capture_output=True, text=True)
        os.replace(part, out)


@functools.cache
def library() -> ctypes.CDLL | None:
    """The custom call's library, built on first need and registered as ``TARGET``; None where it cannot be."""
    tag = hashlib.sha256(SOURCE.read_bytes() + f"{jax.__version__} {mujoco.__version__}".encode()).hexdigest()[:16]
    try:
        path = cache_dir() / f"native_step-{tag}.so"  # RuntimeError: no home directory
        if not path.exists():
            _build(path)
        lib = ctypes.CDLL(str(path))
    except (OSError, RuntimeError, subprocess.CalledProcessError) as e:
        why = (getattr(e, "stderr", None) or str(e)).strip().splitlines()
        print(f"mjx_biped: the native step's FFI custom call could not be built ({why[-1] if why else e}); "
              "stepping through jax.pure_callback instead", file=sys.stderr)
        return None
    lib.mjxb_context.argtypes = [ctypes.c_void_p, ctypes.c_int, RESOLVER]
    lib.mjxb_context.restype = ctypes.c_int64
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.MjxbNativeStep), platform="cpu")
    return lib


def context(lib: ctypes.CDLL, stepper: native.Stepper) -> int:
    """The custom call's ``context`` attribute for ``stepper``: its nominal model and threads; perturbed models from
    ``stepper.model`` (built once each, on the first cycle that needs them, and shared with the callback path)."""
    def resolve(tilt: float, added_mass: float) -> int | None:
        try:
            return stepper.model(tilt, added_mass)._address
        except Exception as e:  # C cannot take the exception: the custom call fails instead
            print(f"mjx_biped: no native model for tilt {tilt}, added mass {added_mass}: {e}", file=sys.stderr)
            return None

    cb = RESOLVER(resolve)
    _KEEP.append((stepper, cb))
    return int(lib.mjxb_context(stepper.m._address, stepper.threads, cb))
