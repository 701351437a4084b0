"""Devices for the chain axis on a CPU: one XLA host device per core.

The engine shards chains over all local devices (``sa.make_runner``).  On a
GPU or TPU host that needs nothing; on a CPU, XLA exposes one device that
spreads each small operation over its threads, which is slower for this
workload than one single-threaded device per core (DESIGN.md §4;
BENCHMARKS.md measures both).  ``use_cpu_cores`` asks XLA for the latter and,
where asked, for loops compiled whole (``LOOP_OPTION``).
"""

from __future__ import annotations

import os
import warnings

DEVICE_FLAG = "--xla_force_host_platform_device_count"
THREAD_FLAG = "--xla_cpu_multi_thread_eigen"
OPTIONS_FLAG = "--xla_backend_extra_options"
# XLA:CPU runs a while loop op by op, one dispatch per operation and iteration, once its body moves more than
# 1 KB; under this threshold it compiles the loop into one function.  An online SA epoch (K proposals over 7,368
# parameters) is such a loop: compiled whole it runs ~2x faster, but it rounds differently in the last bit and
# compiles longer; the offline engine ran ~7 % slower with it, to the same bits (BENCHMARKS.md).  A loop that
# holds a scatter, a sort or a custom call is never compiled whole.
LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold=1000000000"


def cpu_cores() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def compiles_loops_whole() -> bool:
    """Whether this process's XLA compiles loops whole (``LOOP_OPTION`` in ``XLA_FLAGS``)."""
    return LOOP_OPTION in os.environ.get("XLA_FLAGS", "")


def use_cpu_cores(n: int | None = None, whole_loops: bool = False) -> None:
    """Asks JAX for ``n`` (default: all) single-threaded CPU devices (``jax_num_cpu_devices`` and ``XLA_FLAGS``).

    Call it before JAX runs its first computation.  If ``XLA_FLAGS`` already
    sets either flag, it is left alone: the environment wins, so
    ``XLA_FLAGS=--xla_force_host_platform_device_count=1`` runs JAX's default
    set-up (one multi-threaded CPU device).  Accelerator devices are unaffected.
    With ``whole_loops`` (the online CLIs), loops are also compiled whole
    (``LOOP_OPTION``), unless ``XLA_FLAGS`` sets ``--xla_backend_extra_options``
    itself; like the devices, only by the first call (a process that inherits
    the flags, e.g. from a test session, keeps its parent's).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if DEVICE_FLAG in flags or THREAD_FLAG in flags:
        return
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n or cpu_cores())
    except RuntimeError:  # raised once the backends are up: too late for either setting
        warnings.warn("JAX is already initialised: use_cpu_cores() has no effect", stacklevel=2)
        return
    loops = f" {OPTIONS_FLAG}={LOOP_OPTION}" if whole_loops and OPTIONS_FLAG not in flags else ""
    os.environ["XLA_FLAGS"] = f"{flags} {THREAD_FLAG}=false{loops}".strip()
