"""What the benchmark scripts share: the machine's description, the code version, the report's section."""

from __future__ import annotations

import os
import platform
import resource
import statistics
import subprocess


def peak_rss_mib() -> float:
    """This process's peak resident set size (``ru_maxrss`` is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    except OSError:
        names = []
    return names[0] if names else platform.processor() or "unknown CPU"


def code_version() -> str:
    """The git commit of the package measured, marked when ``mjx_biped/`` has uncommitted changes."""
    here = os.path.dirname(os.path.abspath(__file__))
    git = lambda *a: subprocess.run(["git", *a], cwd=here, capture_output=True, text=True).stdout.strip()
    try:
        commit, dirty = git("rev-parse", "--short", "HEAD"), git("status", "--porcelain", "--", "../mjx_biped")
    except OSError:
        return "unknown (no git)"
    return (commit or "unknown") + (" + uncommitted changes in mjx_biped/" if dirty else "")


def spread(rates: list[float]) -> str:
    """Half the min-max range over the median, as a percentage."""
    return f"±{50 * (max(rates) - min(rates)) / statistics.median(rates):.0f}%"


def write_section(path: str, section: str, start: str, end: str) -> None:
    """Replaces the part of ``path`` from ``start`` to ``end`` (appends ``section``, or creates the file, if missing)."""
    try:
        with open(path) as f:
            text = f.read()
    except FileNotFoundError:
        text = "# Benchmarks\n"
    if start in text and end in text:
        head, rest = text.split(start, 1)
        text = head + section + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    with open(path, "w") as f:
        f.write(text)


def publish(section: str, path: str | None, start: str, end: str, log, t_start: float) -> int:
    """Prints a benchmark's markdown section, writes it into ``path`` (if given) and logs the wall time."""
    import time

    print(section)
    if path:
        write_section(path, section, start, end)
        log(f"wrote the section into {path}")
    log(f"done in {time.perf_counter() - t_start:.0f} s")
    return 0
