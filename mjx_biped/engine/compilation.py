"""What is compiled once and kept between runs: the native step's library and XLA's programs.

Both live under ``cache_dir()``: ``$MJX_BIPED_CACHE``, else
``$XDG_CACHE_HOME/mjx_biped`` or ``~/.cache/mjx_biped``.  A run's compiled
programs (an SA chunk, the online loop: 5-20 s of compile on a 2-core CPU) go
to JAX's persistent compilation cache there (``use_cache``), so a second run
with the same shapes and static settings loads them instead of compiling.
Programs with a ``jax.pure_callback`` are not kept (JAX's rule).  Nothing is
evicted (an entry is ~0.1-5 MB): delete the directory to reclaim it.
"""

from __future__ import annotations

import os
import pathlib

MIN_COMPILE_SECONDS = 0.2  # programs that compile faster are not worth a file
OFF = "MJX_BIPED_COMPILATION_CACHE"  # set to 0 to compile every run afresh


def cache_dir() -> pathlib.Path:
    """Where compiled work is kept (``RuntimeError`` where there is no home directory)."""
    if os.environ.get("MJX_BIPED_CACHE"):
        return pathlib.Path(os.environ["MJX_BIPED_CACHE"])
    return pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache") / "mjx_biped"


def use_cache() -> None:
    """Turns on JAX's persistent compilation cache in ``cache_dir() / "xla"``.

    Left alone where ``$MJX_BIPED_COMPILATION_CACHE`` is ``0`` or JAX already
    has a cache directory (``JAX_COMPILATION_CACHE_DIR`` or
    ``jax.config``): the user's choice wins.  Not in a run of several
    processes, whose identical programs would be written to one file at once.
    Call it before the first compile, after ``distributed.initialize``.
    """
    import jax

    if os.environ.get(OFF, "1") == "0" or jax.config.jax_compilation_cache_dir or jax.process_count() > 1:
        return
    try:
        path = cache_dir() / "xla"
    except RuntimeError:  # no home directory: compile every run
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
